"""Calibrated intervals on evaluation rows, and the ``ensemble`` method built from them.

`calibrate` learns one `greenhouse_vision.uncertainty.Calibration` per method from `evaluate_crops` rows with known
volumes (their ``u_*`` features), then the ensemble's from out-of-fold member intervals; `apply_calibrations`
adds ``volume_std_cm3``, ``lower_cm3`` / ``upper_cm3`` (the 90 % interval), ``calibrated_cm3`` (bias-corrected),
``covered`` and ``flagged`` to rows, and `ensemble_rows` adds the ensemble's rows. `uncertainty_summary`,
`distance_table` and `reliability_figure` report coverage and sharpness beside MRVE.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from greenhouse_vision.ensemble import combine, ensemble_features, member_correlation
from greenhouse_vision.uncertainty import COVERAGE, Calibration, fit_calibration
from greenhouse_vision.uncertainty import DISTANCE_BINS as INTERVAL_BINS

__all__ = [
    "ENSEMBLE",
    "DISTANCE_BINS",
    "calibrate",
    "apply_calibrations",
    "ensemble_rows",
    "uncertainty_summary",
    "distance_table",
    "reliability_figure",
]

log = logging.getLogger(__name__)

ENSEMBLE = "ensemble"
DISTANCE_BINS = (0.0, *INTERVAL_BINS, math.inf)  # metres: the crop's median depth, as in docs/results.md
FLAG_WIDTH = 1.0  # default: a crop whose 90 % interval is wider than its volume is flagged


def _features(rows: list[dict], ignore: Sequence[str] = ()) -> dict[str, np.ndarray]:
    names = dict.fromkeys(k for r in rows for k in r if k.startswith("u_") and k[2:] not in ignore)
    return {n[2:]: np.array([r.get(n, math.nan) for r in rows], dtype=np.float64) for n in names}


def _domain(rows: list[dict]) -> dict[str, np.ndarray]:
    """The rows' crop domains (their ``d_*`` keys, `greenhouse_vision.domain.crop_domain`), name → ``(M,)``."""
    names = dict.fromkeys(k for r in rows for k in r if k.startswith("d_"))
    return {n[2:]: np.array([r.get(n, math.nan) for r in rows], dtype=np.float64) for n in names}


def _logs(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    predicted = np.array([r["volume_cm3"] if r["found"] else math.nan for r in rows], dtype=np.float64)
    true = np.array([r["true_volume_cm3"] for r in rows], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log(np.where(predicted > 0, predicted, np.nan)), np.log(np.where(true > 0, true, np.nan))


def _by_method(rows: list[dict]) -> dict[str, list[dict]]:
    grouped: dict[str, list[dict]] = {}
    for row in rows:
        grouped.setdefault(row["method"], []).append(row)
    return grouped


def calibrate(
    rows: list[dict],
    coverage: float = COVERAGE,
    location: str = "distance",
    ensemble: bool = True,
    folds: int = 5,
    ignore: Sequence[str] = (),
    correlated: bool = True,
) -> dict[str, Calibration]:
    """One calibration per method of ``rows`` (found crops with a known volume), plus ``ensemble``'s over the
    methods calibrated when ``ensemble`` and there are at least two. A method with too few answers is left out
    (with a warning); ValueError when none can be calibrated. ``ignore`` names uncertainty features (without
    the rows' ``u_`` prefix) that no calibration may read: an ablation, or a feature your runtime cannot give.

    The ensemble is calibrated on member intervals from ``folds``-fold cross-fitting (each crop's member intervals
    from calibrations that did not see it), so its own calibration does not learn from members' in-sample
    optimism. ``correlated``: the ensemble weighs its members by the correlation of their out-of-fold errors as
    well as by their σ (stored in its calibration; `greenhouse_vision.ensemble.combine`); False: as independent.
    """
    available = {k[2:] for r in rows for k in r if k.startswith("u_")}
    unknown = sorted(set(ignore) - available)
    if unknown:  # a misspelt name would otherwise ablate nothing, silently
        raise ValueError(f"unknown uncertainty features {unknown} to ignore; these rows have {sorted(available)}")
    grouped = {m: r for m, r in _by_method(rows).items() if m != ENSEMBLE}
    calibrations, problems = {}, []
    for method, mine in grouped.items():
        log_predicted, log_true = _logs(mine)
        try:
            features = _features(mine, ignore)
            calibrations[method] = fit_calibration(
                method, log_predicted, log_true, features, coverage, location, domain=_domain(mine)
            )
        except ValueError as error:  # one method with too few answers does not stop the others
            problems.append(str(error))
            log.warning("not calibrated: %s", error)
    if not calibrations:
        raise ValueError("no method could be calibrated: " + "; ".join(problems))
    if ensemble and len(calibrations) >= 2:
        members = list(calibrations)
        out_of_fold = {m: _cross_fitted(grouped[m], coverage, location, folds, ignore) for m in members}
        table = _member_table({m: grouped[m] for m in members}, out_of_fold)
        correlation = None
        if correlated:  # how alike the members' out-of-fold errors are, for the combination's weights
            centers, sigmas, _, true = _member_arrays(table, members)
            correlation = member_correlation(centers, sigmas, np.log(true))
        center, sigma, spread, count, base, true = _combined(table, members, correlation)
        features = ensemble_features(sigma, spread, count, base)
        domain = _domain([table[k]["base"] for k in sorted(table)])
        calibration = fit_calibration(
            ENSEMBLE, center, np.log(true), features, coverage, location="constant", domain=domain
        )
        calibration.report["members"] = members
        if correlation is not None:
            calibration.report["correlation"] = np.round(correlation, 6).tolist()
        calibrations[ENSEMBLE] = calibration
    return calibrations


def _cross_fitted(rows: list[dict], coverage: float, location: str, folds: int, ignore: Sequence[str]) -> list[dict]:
    """Each row's member prediction from a calibration fitted on the other folds (crop index mod ``folds``)."""
    out = [None] * len(rows)
    fold = np.array([_crop_key(r) for r in rows]) % folds
    log_predicted, log_true = _logs(rows)
    features = _features(rows, ignore)
    for k in range(folds):
        train, test = fold != k, np.flatnonzero(fold == k)
        subset = {n: v[train] for n, v in features.items()}
        calibration = fit_calibration("fold", log_predicted[train], log_true[train], subset, coverage, location)
        predicted = _predict(calibration, log_predicted[test], {n: v[test] for n, v in features.items()})
        predicted.pop("outside")
        for j, i in enumerate(test):
            out[i] = {key: float(value[j]) for key, value in predicted.items()}
    return out


def _crop_key(row: dict) -> int:
    return int(row["index"])


def _predict(calibration: Calibration, log_predicted, features, domain=None) -> dict[str, np.ndarray]:
    missing = calibration.missing(features)
    size = len(log_predicted)
    features = {**features, **{m: np.full(size, np.nan) for m in missing}}
    return calibration.predict(log_predicted, features, domain)


def _member_table(grouped: dict[str, list[dict]], predictions: dict[str, list[dict]]) -> dict[int, dict]:
    """crop index → {"base": a row of the crop, method: its prediction}."""
    table: dict[int, dict] = {}
    for method, rows in grouped.items():
        for row, predicted in zip(rows, predictions[method]):
            entry = table.setdefault(_crop_key(row), {"base": row})
            if row["found"]:
                entry[method] = predicted
    return table


def _member_arrays(table: dict[int, dict], members: Sequence[str]):
    """Per crop (sorted by index): the members' calibrated log-centres and σ ``(M, K)`` (NaN where one did not
    answer), a row of the crop, and its true volume."""
    keys = sorted(table)
    centers = np.array([[table[k].get(m, {}).get("log_center", math.nan) for m in members] for k in keys])
    sigmas = np.array([[table[k].get(m, {}).get("sigma", math.nan) for m in members] for k in keys])
    bases = [table[k]["base"] for k in keys]
    true = np.array([b["true_volume_cm3"] for b in bases], dtype=np.float64)
    return centers, sigmas, bases, true


def _combined(table: dict[int, dict], members: Sequence[str], correlation=None):
    centers, sigmas, bases, true = _member_arrays(table, members)
    center, sigma, spread = combine(centers, sigmas, correlation)
    count = np.isfinite(centers).sum(1)
    base = {
        "log_distance": np.log(np.maximum([b["distance_m"] for b in bases], 0.05)),
        "log_points": np.log(np.maximum([b["num_points"] for b in bases], 1)),
    }
    return center, sigma, spread, count, base, true


def apply_calibrations(rows: list[dict], calibrations: dict[str, Calibration], flag_width: float = FLAG_WIDTH) -> None:
    """Add each calibrated method's interval columns to its rows, in place (rows of other methods are left alone).

    ``flagged``: the interval is wider than ``flag_width`` times the volume (a crop to check, not to sum blindly).
    """
    for method, mine in _by_method(rows).items():
        if method not in calibrations or method == ENSEMBLE:
            continue
        log_predicted, _ = _logs(mine)
        predicted = _predict(calibrations[method], log_predicted, _features(mine), _domain(mine))
        for i, row in enumerate(mine):
            _interval_columns(row, {k: v[i] for k, v in predicted.items()}, flag_width)


def _interval_columns(row: dict, predicted: dict, flag_width: float) -> None:
    center, sigma = predicted["log_center"], predicted["sigma"]
    lower, upper = math.exp(predicted["log_lower"]), math.exp(predicted["log_upper"])
    volume = row["volume_cm3"]
    ok = row["found"] and math.isfinite(center)
    true = row["true_volume_cm3"]
    row.update(
        {
            "calibrated_cm3": math.exp(center) if ok else math.nan,
            # the lognormal's std around the calibrated volume, in cm³
            "volume_std_cm3": math.exp(center) * math.sqrt(math.expm1(min(sigma**2, 700.0))) if ok else math.nan,
            "lower_cm3": lower if ok else math.nan,
            "upper_cm3": upper if ok else math.nan,
            "covered": (lower <= true <= upper) if ok and math.isfinite(true) else None,
            "flagged": ((upper - lower) > flag_width * volume) if ok else None,
            # outside the calibration's domain: why (its interval is widened there), or None
            "outside": "; ".join(predicted.get("outside") or []) or None,
        }
    )


def ensemble_rows(rows: list[dict], calibrations: dict[str, Calibration], flag_width: float = FLAG_WIDTH) -> list[dict]:
    """The ``ensemble`` method's rows: per crop, its members' calibrated log-volumes weighted by inverse variance
    (and by their errors' correlation where the calibration has one), with the ensemble's own calibrated
    interval. Needs ``calibrations[ENSEMBLE]`` and its members' rows."""
    if ENSEMBLE not in calibrations:
        raise ValueError(
            "this calibration has no ensemble (calibrate at least two methods together, e.g. "
            "--methods ransac,pointnet2=CKPT --calibrate cal.json)"
        )
    members = calibrations[ENSEMBLE].report["members"]
    grouped = _by_method(rows)
    absent = [m for m in members if m not in grouped]
    if absent:
        raise ValueError(f"the ensemble needs its members {members}; {absent} not evaluated (add them to --methods)")
    predictions = {}
    for method in members:
        mine = grouped[method]
        log_predicted, _ = _logs(mine)
        predicted = _predict(calibrations[method], log_predicted, _features(mine), _domain(mine))
        predicted.pop("outside")
        predictions[method] = [{k: float(v[i]) for k, v in predicted.items()} for i in range(len(mine))]
    table = _member_table({m: grouped[m] for m in members}, predictions)
    correlation = calibrations[ENSEMBLE].report.get("correlation")  # absent: calibrated as independent
    center, sigma, spread, count, base, true = _combined(table, members, correlation)
    domain = _domain([table[k]["base"] for k in sorted(table)])
    own = _predict(calibrations[ENSEMBLE], center, ensemble_features(sigma, spread, count, base), domain)
    outside = own.pop("outside")
    seconds: dict[int, float] = {}  # each crop's members' time together
    for method in members:
        for row in grouped[method]:
            seconds[_crop_key(row)] = seconds.get(_crop_key(row), 0.0) + row["seconds"]
    out = []
    for j, key in enumerate(sorted(table)):
        entry = table[key]
        found = bool(count[j] > 0)
        volume = math.exp(own["log_center"][j]) if found else math.nan
        row = {
            **{k: entry["base"][k] for k in ("file", "fruit", "object_id", "frame_id", "distance_m", "num_points")},
            "index": key,
            "method": ENSEMBLE,
            "found": found,
            "volume_cm3": volume,
            "true_volume_cm3": true[j],
            "rve": (abs(volume - true[j]) / true[j] if found else 1.0) if math.isfinite(true[j]) else math.nan,
            "iou": math.nan,
            "num_inliers": 0,
            "inlier_precision": math.nan,
            "inlier_recall": math.nan,
            "seconds": seconds[key],
            "reason": None if found else "no member method found a volume",
            "u_members": float(count[j]),
            **{k: v for k, v in entry["base"].items() if k.startswith("d_")},
        }
        _interval_columns(row, {**{k: float(v[j]) for k, v in own.items()}, "outside": outside[j]}, flag_width)
        out.append(row)
    return out


def _widest_share(mine: list[dict], fraction: float = 0.1, oracle: bool = False) -> float | None:
    """The share of the total absolute volume error (cm³) in the ``fraction`` of crops with the widest intervals
    in cm³: what leaving them out of a yield total would remove. The error is the calibrated volume's (the one a
    yield report sums). ``oracle`` ranks by the error itself instead: the most any flag of that many crops could
    remove (errors of similar size everywhere leave little for any flag to find)."""
    usable = [r for r in mine if r.get("covered") is not None and r["found"]]
    if len(usable) < 10:
        return None
    width = np.array([r["upper_cm3"] - r["lower_cm3"] for r in usable])
    error = np.array([abs(r["calibrated_cm3"] - r["true_volume_cm3"]) for r in usable])
    widest = np.argsort(-(error if oracle else width))[: max(1, round(fraction * len(usable)))]
    return float(error[widest].sum() / error.sum()) if error.sum() > 0 else None


def uncertainty_summary(rows: list[dict]) -> dict[str, dict]:
    """Per method with intervals: ``coverage`` (of the 90 % intervals, found crops with truth), ``sharpness``
    (median interval width over the volume), ``mrve_calibrated`` (MRVE of the bias-corrected volumes, failures
    as 1), ``flagged_rate``, ``outside_rate`` (crops outside the calibration's domain), ``widest10_error_share``
    and ``top10_error_share`` (the oracle's: `_widest_share`)."""
    summary = {}
    for method, mine in _by_method(rows).items():
        covered = [r["covered"] for r in mine if r.get("covered") is not None]
        if not covered:
            continue
        found = [r for r in mine if r["found"] and math.isfinite(r.get("lower_cm3", math.nan))]
        rve = [
            abs(r["calibrated_cm3"] - r["true_volume_cm3"]) / r["true_volume_cm3"]
            if r["found"] and math.isfinite(r.get("calibrated_cm3", math.nan))
            else 1.0
            for r in mine
            if r["true_volume_cm3"] > 0
        ]
        summary[method] = {
            "coverage": float(np.mean(covered)),
            "sharpness": float(np.median([(r["upper_cm3"] - r["lower_cm3"]) / r["volume_cm3"] for r in found])),
            "mrve_calibrated": float(np.mean(rve)) if rve else None,
            "flagged_rate": float(np.mean([bool(r["flagged"]) for r in found])),
            "outside_rate": float(np.mean([r.get("outside") is not None for r in found])),
            "widest10_error_share": _widest_share(mine),
            "top10_error_share": _widest_share(mine, oracle=True),
        }
    return summary


def distance_table(rows: list[dict], bins: Sequence[float] = DISTANCE_BINS) -> str:
    """Markdown: per method and distance bin, MRVE, interval coverage and median relative width."""
    labels = [f"{lo:.1f}–{hi:.1f} m" if math.isfinite(hi) else f"≥ {lo:.1f} m" for lo, hi in zip(bins, bins[1:])]
    lines = ["| method | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for method, mine in _by_method(rows).items():
        cells = []
        for lo, hi in zip(bins, bins[1:]):
            inside = [r for r in mine if lo <= r["distance_m"] < hi and math.isfinite(r["rve"])]
            if not inside:
                cells.append("–")
                continue
            mrve = np.mean([r["rve"] for r in inside])
            covered = [r["covered"] for r in inside if r.get("covered") is not None]
            cell = f"{mrve:.3f}"
            if covered:
                width = np.median([(r["upper_cm3"] - r["lower_cm3"]) / r["volume_cm3"] for r in inside if r["found"]])
                cell += f" · {np.mean(covered):.2f} · ±{width / 2:.2f}"
            cells.append(f"{cell} ({len(inside)})")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("cells: MRVE · 90 % interval coverage · median half-width over the volume (crops)")
    return "\n".join(lines)


def reliability_figure(rows: list[dict], levels: Sequence[float] = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95)):
    """A reliability diagram: per method, the fraction of true volumes inside the central interval of each
    nominal level (lognormal around the calibrated volume with the calibrated σ) against that level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from greenhouse_vision.uncertainty import _normal_quantile

    figure, axis = plt.subplots(figsize=(4.5, 4.5))
    axis.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1, label="calibrated")
    for method, mine in _by_method(rows).items():
        usable = [r for r in mine if r.get("covered") is not None]
        if not usable:
            continue
        z = np.array(
            [
                abs(math.log(r["true_volume_cm3"] / r["calibrated_cm3"]))
                / math.sqrt(math.log1p((r["volume_std_cm3"] / r["calibrated_cm3"]) ** 2))
                for r in usable
            ]
        )
        observed = [float(np.mean(z <= _normal_quantile(0.5 + level / 2))) for level in levels]
        axis.plot(levels, observed, marker="o", label=method)
    axis.set_xlabel("nominal coverage")
    axis.set_ylabel("observed coverage")
    axis.set_xlim(0.4, 1)
    axis.set_ylim(0.4, 1)
    axis.legend(loc="upper left")
    axis.set_title("interval reliability")
    figure.tight_layout()
    return figure

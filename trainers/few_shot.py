"""Few-shot calibration: a calibration learned elsewhere, moved to your camera and fruit with a handful of them.

A calibration learned from thousands of crops (`calibrate`: a bias model, a σ model on the crop's features, the
ensemble's weights) carries its *shape* to a new capture, but not its *level*: a depth scale 2 % off, mixed
pixels at a time-of-flight camera's edges or fruit unlike the calibration's move a method's whole log-error by a
constant, and stretch it. Ten to twenty measured fruit pin those two numbers per method, not a new model: learning
a bias slope and σ features from 9 fruit fits those fruit (measured: it made the ensemble worse on the others).

`few_shot(base, rows)` therefore keeps every base calibration and changes, per method,

- its **bias**: the mean over fruit of ``log(calibrated / true)`` (each fruit's views averaged first: the views of
  one fruit are not independent), shrunk towards 0 as a normal prior of std ``prior_bias`` (a ±25 % volume shift
  is a large camera or fruit change) against that mean's standard error: ``b = m · τ² / (τ² + s²/n)``. Many
  agreeing fruit move it the whole way; one or two noisy ones only part of it.
- its **width**: the factor ``k`` on the base interval's two half-widths that covers ``coverage`` of the fruit's
  crops around the new centre, each fruit's bias left out of its own residual (leave-one-fruit-out, so the
  bias's own error is in the width) and the quantile's level raised by ``(1 + 1/n)`` (split-conformal's
  finite-sample rank, per fruit, each fruit weighing 1). A wider domain widens at once; a narrowing is shrunk
  towards 1 with ``narrow_prior`` pseudo-fruit (too few fruit must not promise more than the base did).

and the ensemble's: the members updated without each fruit give that fruit's ensemble estimate (cross-fitted, as
`calibrate` makes the base); if a single member beats the ensemble on those held-out fruit by more than twice the
paired difference's standard error (a tie by chance does not count), the ensemble becomes that member
(``report["members"]``, with the base list kept as ``few_shot["base_members"]``), so a capture where one member
fails does not drag the other down. Then the ensemble's own bias and width are updated as a member's.

Both stay a `Calibration` (the bias adds to ``location[0]``, ``log k`` to ``log_scale[0]``): the runtime, `load`,
gv-predict and the ONNX metadata read a few-shot file as any other. ``report["few_shot"]`` records what was done.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Mapping, Sequence

import numpy as np

from greenhouse_vision.domain import domain_ranges, merge_ranges
from greenhouse_vision.ensemble import ensemble_features
from greenhouse_vision.trainers.calibration import (
    ENSEMBLE,
    _by_method,
    _combined,
    _crop_key,
    _domain,
    _features,
    _logs,
    _member_arrays,
    _predict,
)
from greenhouse_vision.uncertainty import Calibration, _quantile_z

__all__ = ["PRIOR_BIAS", "NARROW_PRIOR", "MIN_FRUIT", "fruit_keys", "few_shot", "shift"]

log = logging.getLogger(__name__)

PRIOR_BIAS = 0.25  # std of a domain's log-bias a priori: a 25 % volume shift (≈ 8 % in each length) is a big one
NARROW_PRIOR = 10.0  # pseudo-fruit holding a narrower interval towards the base's width
MIN_FRUIT = 30  # below this many distinct fruit, learn no calibration from scratch: update one (few-shot)


def fruit_keys(rows: Sequence[Mapping]) -> list[str]:
    """Each row's fruit: its ``object_id`` (several views of one fruit share it), else its file, else its index."""
    keys = []
    for row in rows:
        key = row.get("object_id") or row.get("file") or f"#{row['index']}"
        keys.append(str(key))
    return keys


def _fruit_means(values: np.ndarray, fruit: np.ndarray, count: int) -> np.ndarray:
    return np.bincount(fruit, weights=values, minlength=count) / np.bincount(fruit, minlength=count)


def _shrunk_bias(means: np.ndarray, base_variance: float, prior: float) -> float:
    """The prior-shrunk mean of per-fruit residual means (see the module docstring); ``base_variance`` stands
    for one pseudo-fruit's spread so that one or two fruit do not set the standard error alone."""
    n = len(means)
    if n == 0:
        return 0.0
    spread = float(((means - means.mean()) ** 2).sum())  # (n − 1) × the sample variance
    variance = (base_variance + spread) / n
    weight = prior**2 / (prior**2 + variance / n)
    return float(weight * means.mean())


def shift(
    center: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    log_true: np.ndarray,
    fruit: Sequence[str],
    coverage: float,
    prior_bias: float = PRIOR_BIAS,
    narrow_prior: float = NARROW_PRIOR,
) -> dict:
    """One method's few-shot update from its base-calibrated ``center`` and interval ``lower``/``upper`` (log,
    ``(M,)``) on crops with known ``log_true``, grouped by ``fruit``: ``bias`` (subtract from the centre),
    ``width`` (the factor on both half-widths), and what they came from. Rows with a NaN are left out."""
    center, lower, upper, log_true = (np.asarray(a, dtype=np.float64) for a in (center, lower, upper, log_true))
    keep = np.isfinite(center) & np.isfinite(lower) & np.isfinite(upper) & np.isfinite(log_true)
    names, fruit_index = np.unique(np.asarray(fruit, dtype=object)[keep].astype(str), return_inverse=True)
    center, lower, upper, log_true = center[keep], lower[keep], upper[keep], log_true[keep]
    n = len(names)
    if n == 0:
        raise ValueError("no crop with a calibrated estimate and a known volume: nothing to update from")
    z = _quantile_z(coverage)
    base_variance = float(np.median((upper - lower) / (2 * z)) ** 2)
    residual = center - log_true
    means = _fruit_means(residual, fruit_index, n)
    bias = _shrunk_bias(means, base_variance, prior_bias)
    left_out = np.array([_shrunk_bias(np.delete(means, g), base_variance, prior_bias) for g in range(n)])
    moved = residual - left_out[fruit_index]  # > 0: the new centre lies above the truth, the lower side must reach
    below, above = np.maximum(center - lower, 1e-9), np.maximum(upper - center, 1e-9)
    needed = np.where(moved > 0, moved / below, -moved / above)
    weights = 1.0 / np.bincount(fruit_index, minlength=n)[fruit_index]  # each fruit weighs 1
    level = min(1.0, coverage * (1 + 1 / n))
    order = np.argsort(needed)
    cumulative = np.cumsum(weights[order]) / n
    raw_width = float(needed[order][min(len(order) - 1, int(np.searchsorted(cumulative, level - 1e-12)))])
    raw_width = max(raw_width, 1e-3)
    width = raw_width if raw_width >= 1 else raw_width ** (n / (n + narrow_prior))
    covered = (np.abs(moved) <= np.where(moved > 0, below, above) * width).mean()
    return {
        "bias": bias,
        "width": float(width),
        "raw_bias": float(means.mean()),
        "raw_width": raw_width,
        "fruit": int(n),
        "crops": int(len(center)),
        "held_out_coverage": float(covered),
    }


def _moved(calibration: Calibration, update: Mapping, report: Mapping, rows: list[dict]) -> Calibration:
    """``calibration`` with ``update``'s bias and width folded into its intercepts (see the module docstring), and
    its domain grown to hold the measured crops (``rows``)."""
    out = copy.deepcopy(calibration)
    out.location[0] += update["bias"]
    out.log_scale[0] += math.log(update["width"])
    out.report = {**out.report, **report}
    if out.domain:
        domain = _domain(rows)
        measured = domain_ranges([{k: float(v[i]) for k, v in domain.items()} for i in range(len(rows))], (0, 1))
        out.domain = merge_ranges(out.domain, measured)
    return out


def _member_outputs(calibration: Calibration, rows: list[dict]) -> dict[str, np.ndarray]:
    """The base calibration's outputs on the measured crops, not widened outside its domain: the update takes these
    crops into its domain (`_moved`), so it is measured against the intervals it will apply to them."""
    log_predicted, log_true = _logs(rows)
    predicted = _predict(calibration, log_predicted, _features(rows))
    predicted.pop("outside")
    return {**predicted, "log_true": log_true}


def _update_member(calibration, outputs, fruit, select, priors: tuple[float, float]) -> dict:
    return shift(
        outputs["log_center"][select],
        outputs["log_lower"][select],
        outputs["log_upper"][select],
        outputs["log_true"][select],
        np.asarray(fruit, dtype=object)[select],
        calibration.coverage,
        *priors,
    )


def _apply(outputs: Mapping[str, np.ndarray], update: Mapping) -> dict[str, np.ndarray]:
    """Base outputs → the updated centre, σ and interval (what `_moved`'s calibration would predict)."""
    center = outputs["log_center"] - update["bias"]
    width = update["width"]
    return {
        "log_center": center,
        "sigma": outputs["sigma"] * width,
        "log_lower": center - (outputs["log_center"] - outputs["log_lower"]) * width,
        "log_upper": center + (outputs["log_upper"] - outputs["log_center"]) * width,
    }


def few_shot(
    base: Mapping[str, Calibration],
    rows: list[dict],
    prior_bias: float = PRIOR_BIAS,
    narrow_prior: float = NARROW_PRIOR,
) -> dict[str, Calibration]:
    """``base``'s calibrations updated on ``rows`` (`evaluate_crops` rows of measured fruit, one or more views
    each, grouped by ``object_id``): see the module docstring. Methods of ``base`` absent from ``rows`` are kept
    unchanged (a warning); methods of ``rows`` that ``base`` lacks are not calibrated (a warning). ValueError
    when nothing can be updated or the ensemble's members were not evaluated."""
    grouped = {m: r for m, r in _by_method(rows).items() if m != ENSEMBLE}
    out: dict[str, Calibration] = {}
    members = [m for m in base if m != ENSEMBLE and m in grouped]
    for method in base:
        if method != ENSEMBLE and method not in grouped:
            log.warning("few-shot: %s was not evaluated: its calibration is kept as it was", method)
            out[method] = base[method]
    for method in grouped:
        if method not in base:
            log.warning("few-shot: %s has no base calibration to update: it stays uncalibrated", method)
    if not members:
        raise ValueError(f"none of the evaluated methods {sorted(grouped)} has a base calibration ({sorted(base)})")
    outputs = {m: _member_outputs(base[m], grouped[m]) for m in members}
    fruit = {m: fruit_keys(grouped[m]) for m in members}
    for method in members:
        everything = np.ones(len(grouped[method]), dtype=bool)
        update = _update_member(base[method], outputs[method], fruit[method], everything, (prior_bias, narrow_prior))
        report = {"few_shot": {**update, "base_count": base[method].count}}
        out[method] = _moved(base[method], update, report, grouped[method])
    if ENSEMBLE in base:
        wanted = base[ENSEMBLE].report["members"]
        absent = [m for m in wanted if m not in grouped]
        if absent:
            raise ValueError(f"the ensemble's members {wanted} must all be evaluated to update it; missing {absent}")
        out[ENSEMBLE] = _few_shot_ensemble(base, grouped, outputs, fruit, wanted, prior_bias, narrow_prior)
    return out


def _held_out(base, grouped, outputs, fruit, members, priors) -> dict[int, dict]:
    """`trainers.calibration`'s member table (crop index → ``{"base": a row, member: its output}``, a member only
    where it answered), each member's output updated without the crop's own fruit."""
    table: dict[int, dict] = {}
    for method in members:
        labels = np.asarray(fruit[method], dtype=object)
        for name in np.unique(labels.astype(str)):
            mine = labels == name
            update = {"bias": 0.0, "width": 1.0}  # no other fruit, or none the member answered: the base's
            if (~mine).any():
                try:
                    update = _update_member(base[method], outputs[method], fruit[method], ~mine, priors)
                except ValueError:
                    pass
            moved = _apply({k: v[mine] for k, v in outputs[method].items() if k != "log_true"}, update)
            for j, i in enumerate(np.flatnonzero(mine)):
                row = grouped[method][i]
                entry = table.setdefault(_crop_key(row), {"base": row})
                if row["found"]:
                    entry[method] = {k: float(v[j]) for k, v in moved.items()}
    return table


def _ensemble_outputs(calibration: Calibration, table, members: Sequence[str], correlation) -> dict:
    """Per crop (sorted by index): the ensemble's base-calibrated output from the members' held-out outputs, the
    members' centres ``(M, K)``, the true log-volume and the fruit."""
    center, sigma, spread, count, base, true = _combined(table, members, correlation)
    predicted = _predict(calibration, center, ensemble_features(sigma, spread, count, base))
    predicted.pop("outside")
    centers, _, rows, _ = _member_arrays(table, members)
    with np.errstate(divide="ignore", invalid="ignore"):
        predicted["log_true"] = np.log(np.where(true > 0, true, np.nan))
    predicted["members"] = centers
    predicted["fruit"] = fruit_keys(rows)
    return predicted


def _fruit_errors(center: np.ndarray, log_true: np.ndarray, fruit: Sequence[str]) -> np.ndarray:
    """Per fruit (sorted by name), the mean relative volume error of its crops (a crop without an answer: 1)."""
    error = np.where(np.isfinite(center), np.minimum(np.abs(np.expm1(center - log_true)), 1.0), 1.0)
    names, index = np.unique(np.asarray(fruit, dtype=object).astype(str), return_inverse=True)
    return _fruit_means(error, index, len(names))


def _clearly_better(member: np.ndarray, ensemble: np.ndarray) -> bool:
    """Whether a member's per-fruit errors beat the ensemble's by more than twice their paired difference's
    standard error (one-sided, ≈ 97.5 %): on 20 fruit a tie by chance must not hand the ensemble to one member."""
    difference = ensemble - member
    if len(difference) < 2:
        return False
    return bool(difference.mean() > 2 * difference.std(ddof=1) / math.sqrt(len(difference)))


def _few_shot_ensemble(base, grouped, outputs, fruit, wanted, prior_bias, narrow_prior) -> Calibration:
    calibration = base[ENSEMBLE]
    correlation = calibration.report.get("correlation")
    table = _held_out(base, grouped, outputs, fruit, wanted, (prior_bias, narrow_prior))
    held = _ensemble_outputs(calibration, table, wanted, correlation)
    per_fruit = {ENSEMBLE: _fruit_errors(held["log_center"], held["log_true"], held["fruit"])}
    for k, method in enumerate(wanted):
        per_fruit[method] = _fruit_errors(held["members"][:, k], held["log_true"], held["fruit"])
    errors = {name: float(values.mean()) for name, values in per_fruit.items()}
    better = [m for m in wanted if _clearly_better(per_fruit[m], per_fruit[ENSEMBLE])]
    best = min(better, key=errors.get) if better else ENSEMBLE
    members = list(wanted) if best == ENSEMBLE else [best]
    report = {k: v for k, v in calibration.report.items() if k not in ("members", "correlation")}
    report["members"] = members
    if correlation is not None:
        keep = [wanted.index(m) for m in members]
        report["correlation"] = np.asarray(correlation)[np.ix_(keep, keep)].round(6).tolist()
    if members != list(wanted):
        log.warning(
            "few-shot: on held-out fruit %s alone (%.3f) clearly beats the ensemble (%.3f): the ensemble is now %s",
            best, errors[best], errors[ENSEMBLE], best,
        )  # fmt: skip
        held = _ensemble_outputs(calibration, table, members, report.get("correlation"))
    update = shift(
        held["log_center"], held["log_lower"], held["log_upper"], held["log_true"], held["fruit"],
        calibration.coverage, prior_bias, narrow_prior,
    )  # fmt: skip
    info = {**update, "base_count": calibration.count, "base_members": list(wanted), "held_out_error": errors}
    return _moved(calibration, update, {**report, "few_shot": info}, [r for m in wanted for r in grouped[m]])

"""Yield report for a set of frames: per-object volumes over frames, per-frame totals, total relative error.

Input: the per-crop rows of `trainers.evaluation.evaluate_crops` (each crop carries ``object_id`` and
``frame_id``, as `datasets.rgbd` writes them). A fruit seen in several frames gets the median of its
estimates (failed fits excluded) and their spread; the reference thesis's TotRelVolErr is
|Σ estimated − Σ true| / Σ true over the objects with ground truth.

Rows with calibrated intervals (`trainers.calibration.apply_calibrations`) add, per object, a fused estimate (views
weighted by their inverse variance) with a 90 % interval and a flag when every view's interval is too wide; per
frame and in total, the sum of the unflagged estimates with a 90 % interval and the count left out.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = ["yield_report", "yield_markdown", "yield_figure", "write_yield"]


def yield_report(rows: list[dict]) -> dict[str, dict]:
    """``{method: {objects, frames, total}}`` from per-crop rows (volumes in cm³, distances in metres)."""
    report = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        by_object, by_frame = defaultdict(list), defaultdict(list)
        for row in mine:
            key = row.get("object_id") or row.get("file")
            by_object[str(key)].append(row)
            by_frame[str(row.get("frame_id"))].append(row)
        objects = {}
        for key, group in by_object.items():
            found = [r["volume_cm3"] for r in group if r["found"] and math.isfinite(r["volume_cm3"])]
            true = group[0]["true_volume_cm3"]
            median = float(np.median(found)) if found else float("nan")
            q1, q3 = (float(v) for v in np.percentile(found, [25, 75])) if found else (float("nan"),) * 2
            objects[key] = {
                "frames": len(group),
                "found": len(found),
                "median_cm3": median,
                "iqr_cm3": q3 - q1,
                "min_cm3": float(min(found)) if found else float("nan"),
                "max_cm3": float(max(found)) if found else float("nan"),
                "true_cm3": true,
                "relative_error": abs(median - true) / true if found and math.isfinite(true) else float("nan"),
                "distance_m": float(np.median([r["distance_m"] for r in group])),
            }
            if _has_intervals(group):
                objects[key].update(_fused(group, true))
        frames = {
            key: {
                "crops": len(group),
                "found": sum(r["found"] for r in group),
                "total_cm3": float(sum(r["volume_cm3"] for r in group if r["found"])),
                "true_total_cm3": float(sum(r["true_volume_cm3"] for r in group))
                if all(math.isfinite(r["true_volume_cm3"]) for r in group)
                else float("nan"),
            }
            for key, group in sorted(by_frame.items())
        }
        if _has_intervals(mine):
            for key, group in by_frame.items():
                frames[key].update(_frame_interval(group))
        with_truth = [o for o in objects.values() if math.isfinite(o["true_cm3"])]
        estimated = sum(o["median_cm3"] if math.isfinite(o["median_cm3"]) else 0.0 for o in with_truth)
        true_sum = sum(o["true_cm3"] for o in with_truth)
        errors = [o["relative_error"] if math.isfinite(o["relative_error"]) else 1.0 for o in with_truth]
        report[method] = {
            "objects": objects,
            "frames": frames,
            "total": {
                "objects": len(objects),
                "objects_with_truth": len(with_truth),
                "estimated_cm3": float(
                    sum(o["median_cm3"] for o in objects.values() if math.isfinite(o["median_cm3"]))
                ),
                "true_cm3": true_sum if with_truth else float("nan"),
                "total_rve": abs(estimated - true_sum) / true_sum if with_truth else float("nan"),
                "median_object_error": float(np.median(errors)) if errors else float("nan"),
                "max_object_error": float(max(errors)) if errors else float("nan"),
            },
        }
        if _has_intervals(mine):
            report[method]["total"].update(_total_interval(objects))
    return report


def _has_intervals(rows: list[dict]) -> bool:
    return any(math.isfinite(r.get("lower_cm3", math.nan)) for r in rows)


def _log_sigma(row: dict) -> float:
    """A view's calibrated std of the log-volume (from its lognormal std in cm³)."""
    return math.sqrt(math.log1p((row["volume_std_cm3"] / row["calibrated_cm3"]) ** 2))


def _usable(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["found"] and math.isfinite(r.get("lower_cm3", math.nan)) and r["volume_std_cm3"] > 0]


def _fused(group: list[dict], true: float) -> dict:
    """One fruit's views fused by inverse variance in log space, with an interval that assumes the views'
    errors fully correlated (the same fruit's shape and the same bias in every view): the weighted mean of the
    views' log-interval bounds, never narrower than a typical view's, so it does not claim precision that
    repeated views of one fruit cannot give."""
    views = _usable(group)
    if not views:
        nan = float("nan")
        return {"fused_cm3": nan, "fused_lower_cm3": nan, "fused_upper_cm3": nan, "fused_error": nan, "flagged": True}
    weights = np.array([1 / _log_sigma(r) ** 2 for r in views])
    weights /= weights.sum()
    center = float(np.exp(weights @ np.log([r["calibrated_cm3"] for r in views])))
    lower = float(np.exp(weights @ np.log([r["lower_cm3"] for r in views])))
    upper = float(np.exp(weights @ np.log([r["upper_cm3"] for r in views])))
    return {
        "fused_cm3": center,
        "fused_lower_cm3": lower,
        "fused_upper_cm3": upper,
        "fused_error": abs(center - true) / true if math.isfinite(true) else float("nan"),
        "flagged": all(bool(r.get("flagged")) for r in views),
    }


def _sum_interval(centers, sigmas) -> tuple[float, float, float]:
    """Σ of independent lognormal estimates (cm³) and a 90 % interval from the sum's variance (normal
    approximation, Fenton–Wilkinson's first two moments)."""
    centers, sigmas = np.asarray(centers, dtype=np.float64), np.asarray(sigmas, dtype=np.float64)
    means = centers * np.exp(sigmas**2 / 2)
    variance = float(np.sum(means**2 * np.expm1(sigmas**2)))
    total = float(means.sum())
    half = 1.6448536269514722 * math.sqrt(variance)
    return total, max(0.0, total - half), total + half


def _frame_interval(group: list[dict]) -> dict:
    """A frame's total over its unflagged crops, with a 90 % interval (fruits' errors independent), and how
    many crops were flagged and left out."""
    kept = [r for r in _usable(group) if not r.get("flagged")]
    total, lower, upper = _sum_interval([r["calibrated_cm3"] for r in kept], [_log_sigma(r) for r in kept])
    flagged = sum(bool(r.get("flagged")) for r in group if r["found"])
    return {"calibrated_total_cm3": total, "total_lower_cm3": lower, "total_upper_cm3": upper, "flagged": flagged}


def _total_interval(objects: dict[str, dict]) -> dict:
    """The fused objects' sum (flagged objects left out) with a 90 % interval, and the count left out."""
    kept = [o for o in objects.values() if not o["flagged"] and math.isfinite(o["fused_cm3"])]
    # each object's log σ from its (90 %) fused interval
    sigmas = [math.log(o["fused_upper_cm3"] / o["fused_lower_cm3"]) / (2 * 1.6448536269514722) for o in kept]
    total, lower, upper = _sum_interval([o["fused_cm3"] for o in kept], sigmas)
    truth = [o["true_cm3"] for o in kept]
    true_kept = float(sum(truth)) if kept and all(math.isfinite(t) for t in truth) else float("nan")
    return {
        "fused_cm3": total,
        "fused_lower_cm3": lower,
        "fused_upper_cm3": upper,
        "fused_true_cm3": true_kept,
        "objects_flagged": sum(o["flagged"] for o in objects.values()),
    }


def yield_markdown(report: dict[str, dict]) -> str:
    lines = []
    for method, part in report.items():
        total = part["total"]
        lines += [
            f"### {method}: {total['objects']} objects, {len(part['frames'])} frames",
            "",
            f"total estimated {total['estimated_cm3']:.1f} cm³, true {total['true_cm3']:.1f} cm³, "
            f"total relative volume error **{total['total_rve']:.4f}**; per-object error median "
            f"{total['median_object_error']:.4f}, max {total['max_object_error']:.4f}",
            "",
        ]
        if "fused_cm3" in total:
            lines += [
                f"fused over views (calibrated, inverse-variance): {total['fused_cm3']:.1f} cm³, 90 % interval "
                f"{total['fused_lower_cm3']:.1f}–{total['fused_upper_cm3']:.1f} cm³ over the unflagged objects "
                f"(true {total['fused_true_cm3']:.1f} cm³); {total['objects_flagged']} objects flagged "
                "(every view's interval too wide) and left out",
                "",
            ]
        lines += [
            "| object | frames (fitted) | median cm³ | IQR cm³ | true cm³ | rel. error | distance m |",
            "|---|---|---|---|---|---|---|",
        ]
        for key, o in sorted(part["objects"].items()):
            lines.append(
                f"| {key} | {o['frames']} ({o['found']}) | {o['median_cm3']:.1f} | {o['iqr_cm3']:.1f} | "
                f"{o['true_cm3']:.1f} | {o['relative_error']:.3f} | {o['distance_m']:.2f} |"
            )
        lines += ["", "| frame | crops (fitted) | total cm³ | true total cm³ |", "|---|---|---|---|"]
        for key, f in part["frames"].items():
            lines.append(f"| {key} | {f['crops']} ({f['found']}) | {f['total_cm3']:.1f} | {f['true_total_cm3']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def yield_figure(report: dict[str, dict], rows: list[dict]):
    """Per method: object medians vs truth (IQR bars), and each crop's relative error against distance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(len(report), 2, figsize=(10, 4 * len(report)), squeeze=False)
    for (method, part), (left, right) in zip(report.items(), axes):
        objects = [o for o in part["objects"].values() if math.isfinite(o["true_cm3"])]
        true = [o["true_cm3"] for o in objects]
        left.errorbar(true, [o["median_cm3"] for o in objects], yerr=[o["iqr_cm3"] / 2 for o in objects], fmt="o")
        if true:
            low, high = min(true) * 0.8, max(true) * 1.2
            left.plot([low, high], [low, high], "k--", linewidth=1)
        left.set(xlabel="true volume (cm³)", ylabel="median estimate (cm³)", title=f"{method}: per object")
        mine = [r for r in rows if r["method"] == method and math.isfinite(r["true_volume_cm3"])]
        right.scatter(
            [r["distance_m"] for r in mine],
            [(r["volume_cm3"] - r["true_volume_cm3"]) / r["true_volume_cm3"] if r["found"] else -1.0 for r in mine],
            s=10,
        )
        right.axhline(0, color="k", linewidth=1)
        right.set(xlabel="distance from the camera (m)", ylabel="relative error per crop", title=f"{method}: per crop")
    figure.tight_layout()
    return figure


def write_yield(report: dict[str, dict], rows: list[dict], out: str | Path) -> dict[str, Path]:
    """``yield.json``, ``yield.md`` and ``yield.png`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "yield.json", "markdown": out / "yield.md", "plot": out / "yield.png"}
    paths["json"].write_text(json.dumps(report, indent=2))
    paths["markdown"].write_text(yield_markdown(report))
    figure = yield_figure(report, rows)
    figure.savefig(paths["plot"], dpi=100)
    import matplotlib.pyplot as plt

    plt.close(figure)
    return paths

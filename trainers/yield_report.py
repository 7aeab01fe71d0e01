"""Yield report for a set of frames: per-object volumes over frames, per-frame totals, total relative error.

Input: the per-crop rows of `trainers.evaluation.evaluate_crops` (each crop carries ``object_id`` and
``frame_id``, as `datasets.rgbd` writes them). A fruit seen in several frames gets the median of its
estimates (failed fits excluded) and their spread; the reference thesis's TotRelVolErr is
|Σ estimated − Σ true| / Σ true over the objects with ground truth.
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
    return report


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

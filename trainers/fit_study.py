"""The thesis's fitter studies on our synthetic sets: iterations × noise, method comparison, inlier quality.

Thresholds are chosen per set by `search_threshold` on a separate calibration set (another seed), never on the
crops that are reported.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

from greenhouse_vision.datasets.crops import collate_crops, load_crops
from greenhouse_vision.datasets.synthetic.sets import SyntheticSpec, generate_crop, thesis_sets, write_synthetic_set
from greenhouse_vision.models import build_model
from greenhouse_vision.models.ellipsoid import check_positive
from greenhouse_vision.models.ops import ellipsoid_iou
from greenhouse_vision.models.ransac import CLASSIC, RansacEllipsoid
from greenhouse_vision.trainers.config import save_config, to_dict
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops, markdown_table, summarize

__all__ = ["FitStudyConfig", "hindsight_study", "hindsight_table", "run_fit_study"]

log = logging.getLogger(__name__)


@dataclass
class RansacSettings:
    """Keyword arguments of `RansacEllipsoid` used throughout the study (threshold chosen per set)."""

    num_hypotheses: int = 1000
    threshold: float = 0.001
    residual: str = "sampson"
    max_axis_ratio: float = 2.0
    max_axis_factor: float = 5.0
    confidence: float | None = None
    local_optimization: bool = True
    refit: bool = True
    scoring: str = "marginal"
    segment: bool = True
    fruit: str | None = "any"


@dataclass
class StudyData:
    root: str = "data/synthetic"
    count: int = 100
    calibration_count: int = 30
    num_points: int = 500
    seed: int = 0
    calibration_seed: int = 1


@dataclass
class ThresholdSearch:
    enabled: bool = True
    candidates: tuple[float, ...] = (0.0002, 0.0005, 0.001, 0.002, 0.004)
    metric: str = "iou"


@dataclass
class Hindsight:
    """The fitter at its defaults against every fixed threshold of three scorings, on the crops reported (the best
    threshold "in hindsight": what no user can pick in advance)."""

    enabled: bool = False
    sets: tuple[str, ...] = ("noisy_segment", "realsense_segment", "realsense_clutter", "realistic", "realistic_masked")
    count: int = 200
    thresholds: tuple[float, ...] = (0.0005, 0.001, 0.002, 0.003, 0.004, 0.006)


# The families of fixed-threshold fitters the defaults are held against: the default fitter at another threshold,
# the same with the thesis's inlier count instead of the marginal score, and the thesis's fitter (every point,
# no size prior).
HINDSIGHT_FAMILIES = {
    "marginal": {},
    "count": {"scoring": "count"},
    "thesis": CLASSIC,
}


@dataclass
class FitStudyConfig:
    """``configs/fit/*.yaml``: what `python evaluate.py --config` runs."""

    name: str = "thesis_tables"
    output_dir: str = "runs/fit"
    seed: int = 0
    noise: float = 0.01
    iterations: tuple[int, ...] = (10, 100, 1000, 10000)
    noise_levels: tuple[float, ...] = (0.0, 0.005, 0.01, 0.02)
    methods: tuple[str, ...] = ("ransac", "llsq", "direct", "sphere")
    batch_size: int = 50
    data: StudyData = field(default_factory=StudyData)
    ransac: RansacSettings = field(default_factory=RansacSettings)
    threshold_search: ThresholdSearch = field(default_factory=ThresholdSearch)
    hindsight: Hindsight = field(default_factory=Hindsight)


def _batches(spec: SyntheticSpec, count: int, seed: int, batch_size: int):
    crops = [generate_crop(spec, seed, i) for i in range(count)]
    for start in range(0, count, batch_size):
        batch = collate_crops(crops[start : start + batch_size])
        truth = {k: batch[k] for k in ("center", "semiaxes", "rotation", "volume")}
        yield batch["points"], batch["mask"], truth


def _threshold(config: FitStudyConfig, spec: SyntheticSpec) -> tuple[float, dict]:
    if not config.threshold_search.enabled:
        return config.ransac.threshold, {}
    fitter = build_model("ransac", **to_dict(config.ransac))
    batches = _batches(spec, config.data.calibration_count, config.data.calibration_seed, config.batch_size)
    return search_threshold(fitter, batches, config.threshold_search.candidates, config.threshold_search.metric)


def run_fit_study(config: FitStudyConfig, progress: bool = True) -> dict:
    """Run every study of ``config``; writes study.json, study.md and PNG plots to ``output_dir/name``."""
    out = Path(config.output_dir) / config.name
    save_config(config, out)
    ransac_kwargs = to_dict(config.ransac)
    results: dict = {"thresholds": {}, "comparison": {}, "iterations": {}}
    sections = [f"# Fitter study `{config.name}`", ""]

    # 1. Method comparison on the four thesis sets.
    for name, spec in thesis_sets(config.noise).items():
        spec = replace(spec, num_points=config.data.num_points)
        threshold, scores = _threshold(config, spec)
        results["thresholds"][name] = {"chosen": threshold, "scores": scores}
        folder = write_synthetic_set(config.data.root, spec, config.data.count, config.data.seed, progress)
        crops, _ = load_crops(folder)
        methods = build_methods(config.methods)
        methods["ransac"] = build_model("ransac", **{**ransac_kwargs, "threshold": threshold})
        rows = evaluate_crops(crops, methods, config.batch_size, config.seed, progress)
        summary = summarize(rows)
        results["comparison"][name] = {"summary": summary, "ratios": _ratios(rows)}
        sections += [markdown_table(summary, title=f"{name} (RANSAC threshold {threshold * 1e3:.2f} mm)"), ""]

    keys = ("inlier_precision", "inlier_recall")
    inlier = {name: entry["summary"]["ransac"] for name, entry in results["comparison"].items()}
    sections += ["**RANSAC inliers against the generator's labels**", ""]
    sections += [markdown_table(inlier, keys).replace("| method", "| set"), ""]

    # 2. Iterations × noise for full and segment views (no outliers).
    for view, generator in (("full", "surface"), ("segment", "raycast")):
        for noise in config.noise_levels:
            spec = SyntheticSpec(f"{view}_noise{noise:g}", generator, num_points=config.data.num_points, noise=noise)
            threshold, _ = _threshold(config, spec)
            folder = write_synthetic_set(config.data.root, spec, config.data.count, config.data.seed, progress)
            crops, _ = load_crops(folder)
            methods = {
                f"{h}": build_model("ransac", **{**ransac_kwargs, "threshold": threshold, "num_hypotheses": h})
                for h in config.iterations
            }
            summary = summarize(evaluate_crops(crops, methods, config.batch_size, config.seed, progress))
            results["iterations"][f"{view}/{noise:g}"] = {"threshold": threshold, "summary": summary}
    sections += _iteration_tables(results["iterations"], config)

    # 3. The defaults against the best fixed threshold in hindsight, on the realistic sets too.
    if config.hindsight.enabled:
        results["hindsight"] = hindsight_study(config.hindsight, config.batch_size, config.seed, progress)
        sections += hindsight_table(results["hindsight"])

    (out / "study.json").write_text(json.dumps(results, indent=2))
    (out / "study.md").write_text("\n".join(sections) + "\n")
    _plots(results, config, out)
    print("\n".join(sections))
    print(f"\nwrote {out}/study.md, study.json and plots")
    return results


def hindsight_study(settings: Hindsight, batch_size: int = 50, seed: int = 0, progress: bool = True) -> dict:
    """Per set: the default fitter's summary and, per family of `HINDSIGHT_FAMILIES` and threshold, the summary of
    that fixed-threshold fitter on the same crops."""
    from greenhouse_vision.datasets.synthetic import named_set

    out = {}
    for name in settings.sets:
        crops = [generate_crop(named_set(name), seed, i) for i in range(settings.count)]
        methods = {"default": build_model("ransac")}
        for family, kwargs in HINDSIGHT_FAMILIES.items():
            for threshold in settings.thresholds:
                methods[f"{family}@{threshold * 1e3:g}mm"] = build_model("ransac", **kwargs, threshold=threshold)
        rows = evaluate_crops(crops, methods, batch_size, seed, progress)
        summary = summarize(rows)
        for method, metrics in summary.items():
            ratios = [r["volume_cm3"] / r["true_volume_cm3"] for r in rows if r["method"] == method and r["found"]]
            metrics["max_ratio"] = max(ratios) if ratios else None
            metrics["over_3x"] = sum(ratio > 3 for ratio in ratios)
        out[name] = summary
    return out


def hindsight_table(results: dict) -> list[str]:
    """Markdown: per set, the defaults' MRVE / found / worst ratio and the best fixed threshold of each family."""
    lines = ["**RANSAC at its defaults against the best fixed threshold in hindsight** (MRVE; found rate)", ""]
    families = list(HINDSIGHT_FAMILIES)
    header = "| set | defaults | found | max predicted/true | crops > 3× | " + " | ".join(
        f"best {family} (τ)" for family in families
    )
    lines += [header + " | defaults / best |", "|---|" + "---|" * (5 + len(families))]
    for name, summary in results.items():
        default = summary["default"]
        cells, best = [], float("inf")
        for family in families:
            label, metrics = min(
                ((k, v) for k, v in summary.items() if k.startswith(family + "@")), key=lambda item: item[1]["mrve"]
            )
            best = min(best, metrics["mrve"])
            cells.append(f"{metrics['mrve']:.4f} ({label.split('@')[1]}; found {metrics['found_rate']:.2f})")
        worst = default["max_ratio"]
        lines.append(
            f"| {name} | {default['mrve']:.4f} | {default['found_rate']:.2f} | "
            f"{'–' if worst is None else f'{worst:.2f}'} | {default['over_3x']} | "
            + " | ".join(cells)
            + f" | {default['mrve'] / best:.2f} |"
        )
    return lines + [""]


def _ratios(rows: list[dict]) -> dict[str, list[float]]:
    ratios: dict[str, list[float]] = {}
    for row in rows:
        if row["found"]:
            ratios.setdefault(row["method"], []).append(row["volume_cm3"] / row["true_volume_cm3"])
    return ratios


def _iteration_tables(iterations: dict, config: FitStudyConfig) -> list[str]:
    lines = []
    for metric in ("mean_iou", "mrve"):
        lines += [f"**{metric} by RANSAC iterations × noise (σ as a fraction of the mean semi-axis)**", ""]
        lines.append("| view / noise | " + " | ".join(str(h) for h in config.iterations) + " |")
        lines.append("|---|" + "---|" * len(config.iterations))
        for key, entry in iterations.items():
            values = [entry["summary"][str(h)][metric] for h in config.iterations]
            lines.append(f"| {key} | " + " | ".join(f"{v:.4f}" for v in values) + " |")
        lines.append("")
    return lines


def _plots(results: dict, config: FitStudyConfig, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for metric, label in (("mean_iou", "mean IoU"), ("mrve", "mean relative volume error")):
        figure, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        for axis, view in zip(axes, ("full", "segment")):
            for key, entry in results["iterations"].items():
                if key.startswith(view + "/"):
                    values = [entry["summary"][str(h)][metric] for h in config.iterations]
                    axis.plot(config.iterations, values, marker="o", label=f"σ = {key.split('/')[1]}")
            axis.set_xscale("log")
            axis.set_xlabel("RANSAC iterations (hypotheses)")
            axis.set_title(f"{view} view")
            axis.grid(True, alpha=0.3)
        axes[0].set_ylabel(label)
        axes[0].legend()
        figure.tight_layout()
        figure.savefig(out / f"{metric}_vs_iterations.png", dpi=120)
        plt.close(figure)

    figure, axes = plt.subplots(1, len(results["comparison"]), figsize=(4 * len(results["comparison"]), 3.5))
    for axis, (name, entry) in zip(axes, results["comparison"].items()):
        for method, ratios in entry["ratios"].items():
            axis.hist(torch.tensor(ratios).clamp(0, 3).numpy(), bins=40, range=(0, 3), alpha=0.5, label=method)
        axis.axvline(1.0, color="k", lw=1)
        axis.set_title(name)
        axis.set_xlabel("predicted / true volume")
    axes[0].legend()
    figure.tight_layout()
    figure.savefig(out / "volume_ratio_hist.png", dpi=120)
    plt.close(figure)


def search_threshold(
    fitter: RansacEllipsoid,
    batches: Iterable[tuple[Tensor, Tensor, dict]],
    thresholds: Iterable[float],
    metric: str = "iou",
    seed: int = 0,
) -> tuple[float, dict[float, float]]:
    """The threshold that maximises mean IoU (``metric="iou"``) or minimises mean relative volume error
    (``metric="rve"``) over a dataset.

    Args:
        fitter: the fitter whose ``threshold`` is varied (each candidate runs a copy; ``fitter`` is left as it is).
        batches: ``(points, mask, truth)`` with truth holding ``center``, ``semiaxes``, ``rotation``, ``volume``.
        thresholds: candidates, metres.

    Returns:
        ``(best_threshold, {threshold: score})``; failed fits count as IoU 0 / relative error 1.
    """
    if metric not in ("iou", "rve"):
        raise ValueError(f"metric must be one of ['iou', 'rve'], got {metric!r}")
    batches = list(batches)
    thresholds = [float(t) for t in thresholds]
    for t in thresholds:
        check_positive("threshold", t)
    scores = {}
    for threshold in thresholds:
        candidate = RansacEllipsoid(fitter.settings, threshold=threshold)
        values = []
        for points, mask, truth in batches:
            fit = candidate(points, mask, generator=torch.Generator(points.device).manual_seed(seed))
            if metric == "iou":
                fit = fit.to(torch.float64)
                iou, _ = ellipsoid_iou(
                    fit.center,
                    fit.semiaxes,
                    fit.rotation,
                    truth["center"].double(),
                    truth["semiaxes"].double(),
                    truth["rotation"].double(),
                    generator=torch.Generator(points.device).manual_seed(seed),
                )
                values.append(torch.nan_to_num(iou, nan=0.0))
            else:
                rve = ((fit.volume - truth["volume"]).abs() / truth["volume"]).clamp(max=1.0)
                values.append(torch.nan_to_num(rve, nan=1.0))
        scores[threshold] = float(torch.cat(values).mean())
    pick = max if metric == "iou" else min
    return pick(scores, key=scores.get), scores

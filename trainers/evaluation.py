"""Evaluate volume methods on crops: per-crop rows, per-method summaries, JSON/CSV/Markdown.

Failed fits (``found=False``) count as IoU 0 and as a predicted volume of 0 (relative error 1), so a method
cannot look better by giving up on hard crops; ``found_rate`` is reported beside.
"""

from __future__ import annotations

import csv
import inspect
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from greenhouse_vision.datasets.crops import Crop, collate_crops
from greenhouse_vision.datasets.volume import torch_permutation
from greenhouse_vision.domain import crop_domain
from greenhouse_vision.models import EllipsoidFit, build_model, list_models
from greenhouse_vision.models.ellipsoid import FIT_STATUS
from greenhouse_vision.models.fitter import crop_seed as points_seed
from greenhouse_vision.models.ops import ellipsoid_iou
from greenhouse_vision.preprocess import crop_indices
from greenhouse_vision.resources import SHIPPED_MODELS, shipped
from greenhouse_vision.trainers.tasks import load_model
from greenhouse_vision.uncertainty import hybrid_features

__all__ = [
    "RegressorMethod",
    "build_methods",
    "evaluate_crops",
    "summarize",
    "markdown_table",
    "write_outputs",
]

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("mean_iou", "mrve", "median_rve", "median_ratio", "total_rve", "found_rate", "sec_per_cloud")


def build_methods(
    names: str | Sequence[str],
    iterations: int | None = None,
    threshold: float | None = None,
    test_rotations: int | None = None,
    ransac: dict | None = None,
) -> dict:
    """``"ransac,llsq,direct"`` → ``{name: fitter}``; ``LABEL=CHECKPOINT`` a trained regressor, and a shipped
    model's name (``pointnet2``) the shipped one; unknown names raise ValueError listing the choices.

    ``iterations`` and ``threshold`` apply to the RANSAC fitters, ``ransac`` (keyword arguments such as
    ``segment``, ``scoring``, ``fruit``) to the hard one, ``test_rotations`` to PointNet++ regressors.
    """
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    if not names:
        raise ValueError(f"no methods given; valid methods: {list_models('fitter')} or LABEL=CHECKPOINT")
    methods = {}
    for name in names:
        if name in SHIPPED_MODELS and name not in list_models("fitter"):  # the shipped regressor, by name
            name = f"{name}={shipped(name, 'ckpt')}"
        if "=" in name:
            label, path = (part.strip() for part in name.split("=", 1))
            methods[label] = RegressorMethod(load_model(path, task="volume", test_rotations=test_rotations).network)
            continue
        if name not in list_models("fitter"):
            raise ValueError(
                f"unknown method {name!r}; valid methods: {list_models('fitter')}, {list(SHIPPED_MODELS)} (shipped) "
                "or LABEL=CHECKPOINT.ckpt"
            )
        kwargs = {}
        if "ransac" in name:
            if iterations is not None:
                kwargs["num_hypotheses"] = iterations
            if threshold is not None:
                kwargs["threshold"] = threshold
        if name == "ransac":
            kwargs.update(ransac or {})
        methods[name] = build_model(name, **kwargs)
    return methods


class RegressorMethod:
    """A trained volume regressor behind the fitters' call signature (returns an `EllipsoidFit`).

    Crops are prepared as the ONNX runtime does: a random subset (seeded by the generator) of a crop with more
    points than the network was trained at (``model.num_points``), and smaller crops evenly repeated up to it or
    padded and masked, by the model's ``padding`` attribute. The fit carries only volumes: no ellipsoid (so no
    IoU) and no inliers.
    """

    def __init__(self, model: torch.nn.Module):
        self.model = model.eval()
        self.num_points = int(getattr(model, "num_points", 0)) or None
        self.padding = getattr(model, "padding", "mask")
        self.takes_generator = "generator" in inspect.signature(model.forward).parameters

    @torch.no_grad()
    def __call__(
        self,
        points: torch.Tensor,
        mask: torch.Tensor,
        generator: torch.Generator | None = None,
        seeds: torch.Tensor | None = None,
    ):
        batch, count = mask.shape
        points, mask = _resample(points, mask, self.num_points, self.padding, generator, seeds)
        seeded = {"generator": generator} if self.takes_generator else {}  # the hybrid's fitter samples
        out = self.model(points.float(), mask, **seeded)
        volume = out["volume"].double()
        nan = lambda *shape: torch.full(shape, float("nan"), dtype=torch.float64)
        # (the regressor's spread over test-time rolls, ``log_volume_spread``, is not a feature: it added nothing
        # measurable to its calibration — docs/methods/uncertainty.md — and the ONNX graph does not give it)
        extra = {}
        if "fit_log_volume" in out:  # the hybrid: did its fitter answer, and how far from its own regression
            own = hybrid_features(out["fit_log_volume"].double().numpy(), out["aux_log_volume"].double().numpy())
            extra = {k: torch.from_numpy(v) for k, v in own.items()}
        if "log_volume_scale" in out:  # a heteroscedastic head: the error scale it predicts for this crop
            extra["log_scale"] = out["log_volume_scale"].double()
        return EllipsoidFit(
            center=nan(batch, 3),
            semiaxes=nan(batch, 3),
            rotation=nan(batch, 3, 3),
            volume=volume,
            coefficients=nan(batch, 10),
            inliers=torch.zeros(batch, count, dtype=torch.bool),
            num_inliers=torch.zeros(batch, dtype=torch.long),
            num_hypotheses=torch.zeros(batch, dtype=torch.long),
            num_valid_hypotheses=torch.zeros(batch, dtype=torch.long),
            num_dropped_points=torch.zeros(batch, dtype=torch.long),
            found=torch.isfinite(volume),
            extra=extra,
        )


def _resample(
    points, mask, num_points: int | None, padding: str, generator, seeds=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The crops as `greenhouse_vision.preprocess.pad_crops` gives them to the ONNX model (the same
    `crop_indices` rule; each crop's subset drawn from its own seed, ``seeds (B,)``, `crop_seed`, as the runtime
    and the API draw it; from ``generator`` without seeds); unchanged when ``num_points`` is None."""
    if num_points is None or (padding == "mask" and int(mask.sum(1).max()) <= num_points):
        return points, mask
    width = num_points if padding == "repeat" else min(points.shape[1], num_points)
    out = torch.zeros(len(points), width, 3, dtype=points.dtype)
    keep = torch.zeros(len(points), width, dtype=torch.bool)
    for i in range(len(points)):
        valid = points[i, mask[i]]
        draw = torch_permutation(generator) if seeds is None else np.random.default_rng(int(seeds[i])).permutation
        valid = valid[torch.from_numpy(np.asarray(crop_indices(len(valid), num_points, padding, draw)))]
        out[i, : len(valid)], keep[i, : len(valid)] = valid, True
    return out, keep


def evaluate_crops(
    crops: Sequence[Crop],
    methods: dict[str, Callable],
    batch_size: int = 32,
    seed: int = 0,
    progress: bool = True,
) -> list[dict]:
    """Run every method on every crop; one row per crop and method.

    Row keys: index (the crop's position in ``crops``), file, method, fruit, num_points, found, volume_cm3,
    true_volume_cm3, rve, iou, num_inliers, inlier_precision, inlier_recall, seconds (the batch's time shared per
    crop), reason (why nothing was found), ``d_*``: the crop's `greenhouse_vision.domain.crop_domain` and, for found
    crops, ``u_*``: `crop_features` (uncertainty features).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be ≥ 1, got {batch_size}")
    rows = []
    position = {id(crop): index for index, crop in enumerate(crops)}  # a row's ``index``: its crop in ``crops``
    bar = tqdm(total=len(crops) * len(methods), desc="evaluating", unit="fit", disable=not progress)
    # a crop without a single finite point cannot be batched with anything (a batch of such crops has no width):
    # it is a failed fit for every method, and never ends the run
    empty = [c for c in crops if not np.isfinite(np.asarray(c.points, dtype=np.float64)).all(-1).any()]
    if empty:
        log.warning("%d crops have no finite point (e.g. %s): counted as not found", len(empty), empty[0].path)
        for crop in empty:
            rows += [{"index": position[id(crop)], **_empty_row(crop, name)} for name in methods]
        bar.update(len(empty) * len(methods))
        crops = [c for c in crops if all(c is not e for e in empty)]
    for start in range(0, len(crops), batch_size):
        chunk = list(crops[start : start + batch_size])
        batch = collate_crops(chunk)
        has_labels = [c.inlier is not None and len(c.inlier) == len(c.points) for c in chunk]
        # each crop's randomness from (seed, the crop's own points): a fitter that takes per-cloud seeds gives a crop
        # the same fit at every batch size and position
        seeds = torch.tensor([crop_seed(c, seed) for c in chunk], dtype=torch.long)
        domains = [{f"d_{k}": v for k, v in crop_domain(c.points).items()} for c in chunk]  # the crop, any method
        for name, method in methods.items():
            generator = torch.Generator().manual_seed(seed + start)
            extra = {"seeds": seeds} if _takes_seeds(method) else {}
            began = time.perf_counter()
            with torch.no_grad():  # the differentiable fitter would otherwise build a graph nobody uses
                fit = method(batch["points"], batch["mask"], generator=generator, **extra)
            seconds = (time.perf_counter() - began) / len(chunk)
            iou = _iou(fit, batch, seed + start)
            for i, crop in enumerate(chunk):
                row = _row(crop, name, fit, i, iou[i], batch, has_labels[i], seconds)
                rows.append({"index": position[id(crop)], **row, **domains[i]})
            bar.update(len(chunk))
    bar.close()
    return rows


def crop_seed(crop: Crop, seed: int = 0) -> int:
    """A crop's own seed (`models.fitter.crop_seed` of its points): the same crop, the same seed, anywhere."""
    return points_seed(crop.points, seed)


def _takes_seeds(method) -> bool:
    forward = getattr(method, "forward", method)
    try:
        return "seeds" in inspect.signature(forward).parameters
    except (TypeError, ValueError):
        return False


def _iou(fit, batch, seed: int) -> torch.Tensor:
    truth = torch.isfinite(batch["center"]).all(-1)
    if not bool(truth.any()):
        return torch.full((len(truth),), float("nan"), dtype=torch.float64)
    iou, _ = ellipsoid_iou(
        fit.center.double(),
        fit.semiaxes.double(),
        fit.rotation.double(),
        batch["center"],
        batch["semiaxes"],
        batch["rotation"],
        generator=torch.Generator().manual_seed(seed),
    )
    iou = torch.where(fit.found, iou, torch.zeros_like(iou))
    # Regressors give a volume but no ellipsoid: no IoU.
    iou = torch.where(torch.isfinite(fit.center).all(-1) | ~fit.found, iou, torch.full_like(iou, float("nan")))
    return torch.where(truth, iou, torch.full_like(iou, float("nan")))


def _empty_row(crop: Crop, name: str) -> dict:
    true = crop.volume
    return {
        "file": crop.path,
        "method": name,
        "fruit": crop.fruit,
        "object_id": crop.object_id,
        "frame_id": crop.frame_id,
        "distance_m": float("nan"),
        "num_points": len(crop.points),
        "found": False,
        "volume_cm3": float("nan"),
        "true_volume_cm3": true * 1e6 if true else float("nan"),
        "rve": 1.0 if true else float("nan"),
        "iou": 0.0 if crop.center is not None else float("nan"),
        "num_inliers": 0,
        "inlier_precision": float("nan"),
        "inlier_recall": float("nan"),
        "seconds": 0.0,
        "reason": "no finite point",
    }


def _reason(fit, i: int) -> str:
    """Why ``fit`` found nothing for cloud ``i`` (the fitter's own status where it gives one)."""
    status = getattr(fit, "status", None)
    return FIT_STATUS[int(status[i])] if status is not None else "no valid ellipsoid in this crop"


def _row(crop: Crop, name: str, fit, i: int, iou, batch, has_labels: bool, seconds: float) -> dict:
    found = bool(fit.found[i])
    volume = float(fit.volume[i]) if found else float("nan")
    true = crop.volume
    rve = (abs(volume - true) / true if found else 1.0) if true else float("nan")
    row = {
        "file": crop.path,
        "method": name,
        "fruit": crop.fruit,
        "object_id": crop.object_id,
        "frame_id": crop.frame_id,
        "distance_m": _distance(crop.points),
        "num_points": len(crop.points),
        "found": found,
        "volume_cm3": volume * 1e6,
        "true_volume_cm3": true * 1e6 if true else float("nan"),
        "rve": rve,
        "iou": float(iou),
        "num_inliers": int(fit.num_inliers[i]),
        "inlier_precision": float("nan"),
        "inlier_recall": float("nan"),
        "seconds": seconds,
        "reason": None if found else _reason(fit, i),
    }
    if found:
        row.update({f"u_{k}": v for k, v in fit.features(i, crop.points).items()})
    if has_labels and found and bool(fit.inliers[i].any()):
        n = len(crop.points)
        predicted = fit.inliers[i, :n].numpy()
        truth = np.asarray(crop.inlier, dtype=bool)
        hits = float((predicted & truth).sum())
        row["inlier_precision"] = hits / max(1, predicted.sum())
        row["inlier_recall"] = hits / max(1, truth.sum())
    return row


def _distance(points) -> float:
    """The crop's median depth over its finite points (metres)."""
    points = np.asarray(points, dtype=np.float64)
    finite = points[np.isfinite(points).all(1)]
    return float(np.median(finite[:, 2])) if len(finite) else float("nan")


def _mean(values) -> float | None:
    values = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(values)) if values else None


def _median_ratio(rows: list[dict]) -> float | None:
    """Median predicted / true volume over the found crops with ground truth: the method's bias (1 is unbiased)."""
    ratios = [
        r["volume_cm3"] / r["true_volume_cm3"]
        for r in rows
        if r["found"] and r["true_volume_cm3"] > 0 and math.isfinite(r["volume_cm3"])
    ]
    return float(np.median(ratios)) if ratios else None


def summarize(rows: list[dict]) -> dict[str, dict]:
    """Per-method metrics: mean_iou, mrve, median_rve, median_ratio (median predicted / true: the bias),
    total_rve, found_rate, sec_per_cloud (+ inlier P/R)."""
    summary = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        rve = [r["rve"] for r in mine if not math.isnan(r["rve"])]
        labelled = [r for r in mine if not math.isnan(r["true_volume_cm3"])]
        true_total = sum(r["true_volume_cm3"] for r in labelled)
        predicted_total = sum(r["volume_cm3"] if r["found"] else 0.0 for r in labelled)
        summary[method] = {
            "count": len(mine),
            "mean_iou": _mean(r["iou"] for r in mine),
            "mrve": float(np.mean(rve)) if rve else None,
            "median_rve": float(np.median(rve)) if rve else None,
            "median_ratio": _median_ratio(mine),
            "total_rve": abs(predicted_total - true_total) / true_total if true_total > 0 else None,
            "found_rate": float(np.mean([r["found"] for r in mine])),
            "sec_per_cloud": float(np.sum([r["seconds"] for r in mine]) / len(mine)),
            "inlier_precision": _mean(r["inlier_precision"] for r in mine),
            "inlier_recall": _mean(r["inlier_recall"] for r in mine),
        }
    return summary


def _format(value, key: str) -> str:
    if value is None:
        return "–"
    if key == "sec_per_cloud":
        return f"{value * 1e3:.2f} ms"
    return f"{value:.4f}"


def markdown_table(summary: dict[str, dict], keys: Sequence[str] = SUMMARY_KEYS, title: str | None = None) -> str:
    """A Markdown table, one row per method."""
    lines = [f"**{title}**", ""] if title else []
    lines.append("| method | " + " | ".join(keys) + " |")
    lines.append("|---|" + "---|" * len(keys))
    for method, metrics in summary.items():
        lines.append(f"| {method} | " + " | ".join(_format(metrics.get(k), k) for k in keys) + " |")
    return "\n".join(lines)


def write_outputs(rows, summary, json_path=None, csv_path=None, extra: dict | None = None) -> None:
    """Write the summary JSON (plus ``extra``) and the per-crop CSV where paths are given."""
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps({**(extra or {}), "methods": summary}, indent=2))
    if csv_path and rows:
        Path(csv_path).parent.mkdir(parents=True, exist_ok=True)
        with open(csv_path, "w", newline="") as handle:
            fields = list(dict.fromkeys(key for row in rows for key in row))  # rows of failed fits have fewer keys
            writer = csv.DictWriter(handle, fieldnames=fields, restval="")
            writer.writeheader()
            writer.writerows(rows)

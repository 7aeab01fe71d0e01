"""RANSAC as a teacher: pseudo-labels for crops without (or hiding) their ground-truth volume.

Each training crop's volume is replaced by a fitter's estimate, weighted by the fitter's confidence: the
inlier ratio for the hard fitter, ``1 / (1 + (σ_V / V)²)`` for the soft one (its volume spread across
hypotheses). A crop without a valid fit gets weight 0 (counted, never a NaN). Labels are computed once and
cached in ``cache_dir`` under a key made of the fitter settings and the crops' points, so changing either
recomputes them. Optionally a fraction of the crops keeps its true volume (``labelled_fraction``).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from greenhouse_vision.datasets import collate_crops
from greenhouse_vision.datasets.crops import Crop
from greenhouse_vision.models import build_model, list_models
from greenhouse_vision.models.fitter import crop_seed as points_seed

__all__ = ["TeacherConfig", "PseudoLabelStats", "pseudo_label", "cache_key"]

log = logging.getLogger(__name__)


@dataclass
class TeacherConfig:
    """``enabled``: train on pseudo-labels. ``fitter``/``args``: the teacher (``ransac`` or ``soft_ransac``).
    ``labelled_fraction``: crops (first of the split) that keep their true volume. ``label_val``: pseudo-label the
    validation split too, so no ground truth is seen before the test. ``batch_size``, ``seed``: of the fits."""

    enabled: bool = False
    fitter: str = "ransac"
    args: dict = field(default_factory=lambda: {"threshold": 0.002, "num_hypotheses": 1000})
    labelled_fraction: float = 0.0
    label_val: bool = True
    cache_dir: str | None = None  # default: CROPS_ROOT/.pseudo_labels, or OUTPUT_DIR/pseudo_labels
    batch_size: int = 64
    seed: int = 0

    def __post_init__(self):
        if self.fitter not in ("ransac", "soft_ransac"):
            raise ValueError(f"unknown teacher fitter {self.fitter!r}; valid teachers: ['ransac', 'soft_ransac']")
        if not 0.0 <= self.labelled_fraction <= 1.0:
            raise ValueError(f"labelled_fraction must be in [0, 1], got {self.labelled_fraction}")


@dataclass
class PseudoLabelStats:
    crops: int
    labelled: int
    without_fit: int
    mean_weight: float
    cached: bool
    path: str


def cache_key(crops: Sequence[Crop], config: TeacherConfig) -> str:
    """Digest of the fitter settings and every crop's points (float32 bytes)."""
    digest = hashlib.sha1()
    settings = {k: v for k, v in asdict(config).items() if k in ("fitter", "args", "seed", "batch_size")}
    digest.update(json.dumps(settings, sort_keys=True).encode())
    for crop in crops:
        digest.update(np.ascontiguousarray(np.asarray(crop.points, dtype=np.float32)).tobytes())
    return digest.hexdigest()[:16]


def _fit_all(crops: Sequence[Crop], config: TeacherConfig, progress: bool) -> dict[str, np.ndarray]:
    if config.fitter not in list_models("fitter"):
        raise ValueError(f"unknown fitter {config.fitter!r}")
    fitter = build_model(config.fitter, **config.args)
    volume, semiaxes, weight = [], [], []
    starts = range(0, len(crops), config.batch_size)
    for start in tqdm(starts, desc="pseudo-labels", unit="batch", disable=not progress):
        batch = collate_crops(list(crops[start : start + config.batch_size]))
        chunk = crops[start : start + config.batch_size]
        # the hard fitter seeds each crop by its own points (its label does not depend on its batch)
        seeded = {}
        if config.fitter == "ransac":
            seeded["seeds"] = torch.tensor([points_seed(c.points, config.seed) for c in chunk])
        with torch.no_grad():
            generator = torch.Generator().manual_seed(config.seed + start)
            fit = fitter(batch["points"], batch["mask"], generator=generator, **seeded)
        found = fit.found & torch.isfinite(fit.volume) & (fit.volume > 0)
        if config.fitter == "soft_ransac":
            relative = fit.volume_std / fit.volume.clamp_min(1e-12)
            confidence = 1.0 / (1.0 + relative.square())
        else:
            confidence = fit.num_inliers.double() / batch["mask"].sum(1).clamp_min(1)
        volume.append(torch.where(found, fit.volume.double(), torch.zeros_like(fit.volume.double())).numpy())
        semiaxes.append(torch.where(found.unsqueeze(-1), fit.semiaxes.double(), float("nan")).numpy())
        weight.append(torch.where(found, confidence.double(), torch.zeros_like(confidence.double())).numpy())
    return {"volume": np.concatenate(volume), "semiaxes": np.concatenate(semiaxes), "weight": np.concatenate(weight)}


def pseudo_label(crops: list[Crop], config: TeacherConfig, progress: bool = True) -> PseudoLabelStats:
    """Replace the crops' volumes (and semi-axes) by the teacher's, set ``extra['label_weight']``; in place."""
    if config.cache_dir is None:
        raise ValueError("teacher.cache_dir is not set")
    key = cache_key(crops, config)
    path = Path(config.cache_dir) / f"{config.fitter}-{key}.npz"
    cached = path.is_file()
    if cached:
        with np.load(path) as data:
            labels = {name: data[name] for name in ("volume", "semiaxes", "weight")}
    else:
        labels = _fit_all(crops, config, progress)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **labels)
    labelled = int(round(config.labelled_fraction * len(crops)))
    for index, crop in enumerate(crops):
        if index < labelled and crop.volume is not None:
            crop.extra["label_weight"] = 1.0
            continue
        crop.volume = float(labels["volume"][index]) if labels["weight"][index] > 0 else None
        crop.semiaxes = labels["semiaxes"][index] if labels["weight"][index] > 0 else None
        crop.extra["label_weight"] = float(labels["weight"][index])
    without = int((labels["weight"][labelled:] <= 0).sum())
    if without:
        log.warning("teacher: %d of %d crops have no valid fit; they get weight 0", without, len(crops))
    weights = [c.extra["label_weight"] for c in crops]
    return PseudoLabelStats(len(crops), labelled, without, float(np.mean(weights)), cached, str(path))

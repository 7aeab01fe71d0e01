"""Crops as fixed-size training items for volume regressors: checks, resampling, augmentation, group splits."""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from greenhouse_vision.datasets.crops import Crop
from greenhouse_vision.preprocess import MIN_POINTS, crop_indices, units_problem

__all__ = ["MIN_POINTS", "Augment", "crop_problem", "check_crops", "resample_indices", "PointCloudSet", "split_crops"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Augment:
    """Training-time augmentation.

    Attributes:
        rotate_deg: rotation about the camera's optical axis (z) by U(−rotate_deg, rotate_deg) degrees; the
            fruit stays at its depth, as if the camera had rolled.
        jitter_m: Gaussian jitter σ in metres (clipped at 3σ).
        scale: U(low, high) scaling about the centroid; the volume follows as s³ (1, 1 disables).
    """

    rotate_deg: float = 180.0
    jitter_m: float = 0.0005
    scale: tuple[float, float] = (1.0, 1.0)


def crop_problem(crop: Crop, require_volume: bool = False) -> str | None:
    """Why ``crop`` cannot be used (too few points, NaN/inf, not in metres, missing volume), or None."""
    points = np.asarray(crop.points)
    if len(points) < MIN_POINTS:
        return f"{crop.path or crop.object_id}: {len(points)} points, fewer than {MIN_POINTS}"
    if not np.isfinite(points).all():
        return f"{crop.path or crop.object_id}: points hold NaN or inf"
    units = units_problem(points)
    if units is not None:
        return f"{crop.path or crop.object_id}: {units}"
    if require_volume and (crop.volume is None or not math.isfinite(crop.volume) or crop.volume <= 0):
        return f"{crop.path or crop.object_id}: no ground-truth 'volume' (training and validation need it)"
    return None


def check_crops(crops: Sequence[Crop], strict: bool = False, require_volume: bool = True) -> list[Crop]:
    """The usable crops of ``crops``.

    Crops with fewer than `MIN_POINTS` points or with NaN/inf are skipped with one counted warning (a
    ValueError naming the file under ``strict``). A crop without ``volume`` is always an error when
    ``require_volume``: silently training on part of a labelled set would hide a broken export.
    """
    kept, skipped = [], []
    for crop in crops:
        problem = crop_problem(crop)
        if problem is None and require_volume:
            problem = crop_problem(crop, require_volume=True)
            if problem is not None:
                raise ValueError(problem)
        if problem is None:
            kept.append(crop)
        elif strict:
            raise ValueError(problem)
        else:
            skipped.append(problem)
    if skipped:
        log.warning("skipped %d of %d crops (e.g. %s)", len(skipped), len(crops), skipped[0])
    return kept


def resample_indices(
    count: int, num_points: int, generator: torch.Generator | None = None, repeat: str = "random"
) -> Tensor:
    """``num_points`` indices into ``count`` points: a random subset, or every point plus repeats.

    ``repeat="random"`` draws the repeats (training); ``"even"`` is inference's rule,
    `greenhouse_vision.preprocess.crop_indices` (each point repeated ⌊num_points / count⌋ or ⌈num_points / count⌉
    times in order), with the subset of a larger crop drawn from ``generator``.
    """
    if repeat not in ("random", "even"):
        raise ValueError(f"unknown repeat {repeat!r}; valid: 'random', 'even'")
    if repeat == "even":
        return torch.from_numpy(crop_indices(count, num_points, "repeat", torch_permutation(generator)))
    if count >= num_points:
        return torch.randperm(count, generator=generator)[:num_points]
    extra = torch.randint(count, (num_points - count,), generator=generator)
    return torch.cat([torch.arange(count), extra])


def torch_permutation(generator: torch.Generator | None):
    """``n → torch.randperm(n, generator)`` as numpy: the torch side's RNG for `crop_indices`."""
    return lambda n: torch.randperm(n, generator=generator).numpy()


def _rotation_z(angle: float) -> Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class PointCloudSet(torch.utils.data.Dataset):
    """Crops resampled to ``num_points`` points, optionally augmented.

    Items: ``points (num_points, 3)`` float32 metres, ``mask (num_points,)``, ``volume ()`` m³ (NaN when
    unknown), ``semiaxes (3,)`` metres, descending (NaN when unknown), ``weight ()`` the label's weight
    (``extra['label_weight']``, 1 by default; pseudo-labels carry their confidence), ``index ()``;
    ``colors (num_points, 3)`` in [0, 1] when ``colors=True`` (zeros for crops without colour).

    Without ``augment`` (evaluation), resampling is seeded by ``seed + index`` so each item is fixed and small crops
    repeat their points evenly, as at inference (`evaluate.py`, the ONNX runtime); with it, subsets and repeats are
    drawn from the global torch RNG (seeded per worker by Lightning's ``seed_everything(workers=True)``).

    ``padding`` is the model's (its ``padding`` attribute, as inference prepares crops for it): ``"repeat"`` fills
    a small crop with repeats of its points; ``"mask"`` keeps every point once and pads with masked zeros (the
    hybrid, whose fitter must not draw a point twice into one minimal sample). Larger crops give a subset either way.
    """

    def __init__(
        self,
        crops: Sequence[Crop],
        num_points: int,
        augment: Augment | None = None,
        seed: int = 0,
        colors: bool = False,
        padding: str = "repeat",
    ):
        if num_points < MIN_POINTS:
            raise ValueError(f"num_points must be ≥ {MIN_POINTS}, got {num_points}")
        if padding not in ("repeat", "mask"):
            raise ValueError(f"unknown padding {padding!r}; valid: 'repeat', 'mask'")
        self.padding = padding
        self.crops = list(crops)
        self.num_points = num_points
        self.augment = augment
        self.seed = seed
        self.colors = colors

    def __len__(self) -> int:
        return len(self.crops)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        crop = self.crops[index]
        generator = None if self.augment else torch.Generator().manual_seed(self.seed + index)
        count = len(crop.points)
        if self.padding == "mask" and count < self.num_points:  # every point once, in a random order when training
            pick = torch.randperm(count, generator=generator) if self.augment else torch.arange(count)
        else:
            pick = resample_indices(count, self.num_points, generator, "random" if self.augment else "even")
        points = torch.as_tensor(np.asarray(crop.points), dtype=torch.float32)[pick]
        valid = len(pick)
        volume = float("nan") if crop.volume is None else float(crop.volume)
        semiaxes = torch.full((3,), float("nan"))
        if crop.semiaxes is not None:
            semiaxes = torch.as_tensor(np.sort(np.asarray(crop.semiaxes, dtype=np.float32))[::-1].copy())
        if self.augment is not None:
            points, volume, semiaxes = self._augment(points, volume, semiaxes)
        mask = torch.arange(self.num_points) < valid
        if valid < self.num_points:  # masked zero rows after the crop's points
            points = torch.cat([points, points.new_zeros(self.num_points - valid, 3)])
        item = {
            "points": points,
            "mask": mask,
            "volume": torch.tensor(volume, dtype=torch.float32),
            "semiaxes": semiaxes,
            "weight": torch.tensor(float(crop.extra.get("label_weight", 1.0)), dtype=torch.float32),
            "index": torch.tensor(index),
        }
        if self.colors:
            rgb = torch.zeros(self.num_points, 3)
            if crop.colors is not None:
                rgb[:valid] = torch.as_tensor(np.asarray(crop.colors), dtype=torch.float32)[pick] / 255.0
            item["colors"] = rgb
        return item

    def _augment(self, points: Tensor, volume: float, semiaxes: Tensor) -> tuple[Tensor, float, Tensor]:
        a = self.augment
        if a.rotate_deg > 0:
            angle = math.radians(a.rotate_deg) * (2 * float(torch.rand(())) - 1)
            points = points @ _rotation_z(angle).T
        low, high = a.scale
        if high > low or low != 1.0:
            s = low + (high - low) * float(torch.rand(()))
            centroid = points.mean(0, keepdim=True)
            points = centroid + s * (points - centroid)
            volume, semiaxes = volume * s**3, semiaxes * s
        if a.jitter_m > 0:
            points = points + (a.jitter_m * torch.randn_like(points)).clamp(-3 * a.jitter_m, 3 * a.jitter_m)
        return points, volume, semiaxes


def split_crops(crops: Sequence[Crop], fractions: Sequence[float], seed: int = 0) -> list[list[Crop]]:
    """Split crops into ``len(fractions)`` parts by a hash of their object id (file name when absent).

    Every observation of one fruit (same ``object_id`` across frames) lands in one part, so a validation or
    test fruit is never seen in training; the split is deterministic in ``seed``.
    """
    if not fractions or any(f < 0 for f in fractions) or sum(fractions) <= 0:
        raise ValueError(f"fractions must be non-negative with a positive sum, got {list(fractions)}")
    edges = np.cumsum(fractions) / sum(fractions)
    parts: list[list[Crop]] = [[] for _ in fractions]
    for crop in crops:
        key = f"{seed}:{crop.object_id or crop.path}".encode()
        u = int(hashlib.sha1(key).hexdigest()[:12], 16) / 16**12
        parts[int(np.searchsorted(edges, u, side="right").clip(max=len(parts) - 1))].append(crop)
    return parts

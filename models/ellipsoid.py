"""What every ellipsoid fitter returns, and the input handling they share."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from greenhouse_vision.models.fitter.result import (  # noqa: F401  (re-exported)
    FIT_STATUS,
    STATUS_FOUND,
    STATUS_NO_ELLIPSOID,
    STATUS_TOO_FEW,
    STATUS_UNEXPLAINED,
)
from greenhouse_vision.models.ops import ellipsoid_to_quadric, is_ellipsoid, quadric_to_ellipsoid, quadric_volume

__all__ = [
    "FIT_STATUS",
    "EllipsoidFit",
    "PreparedPoints",
    "check_points",
    "check_positive",
    "fit_from_normalized",
    "prepare_points",
]


@dataclass
class EllipsoidFit:
    """Batched fit result; rows with ``found=False`` hold NaN in every float field.

    Attributes:
        center: ``(B, d)`` metres. semiaxes: ``(B, d)`` metres, descending. rotation: ``(B, d, d)``, columns are
        axis directions. volume: ``(B,)`` m³ (m² for ellipses). coefficients: ``(B, P)`` quadric in the input
        frame, unit norm. inliers: ``(B, N)`` bool. num_inliers: ``(B,)``. num_hypotheses: ``(B,)`` hypotheses
        drawn. num_valid_hypotheses: ``(B,)`` hypotheses that passed the solve, invariant and axis filters.
        num_dropped_points: ``(B,)`` NaN/inf points ignored. found: ``(B,)`` bool.
    """

    center: Tensor
    semiaxes: Tensor
    rotation: Tensor
    volume: Tensor
    coefficients: Tensor
    inliers: Tensor
    num_inliers: Tensor
    num_hypotheses: Tensor
    num_valid_hypotheses: Tensor
    num_dropped_points: Tensor
    found: Tensor
    status: Tensor | None = None  # (B,) int64 index into FIT_STATUS, where the fitter says why it found nothing
    # (B,) per-cloud numbers a method knows about its own answer (e.g. a regressor's spread over rolls), read by
    # `greenhouse_vision.uncertainty.crop_features`
    extra: dict[str, Tensor] | None = None

    def features(self, i: int, points) -> dict[str, float]:
        """The uncertainty features (`greenhouse_vision.uncertainty.crop_features`) of cloud ``i``: its ellipsoid
        and inliers where it has them, soft RANSAC's hypothesis spread, and what the method says of itself
        (``extra``). ``points``: the crop, ``(N, 3)``."""
        from greenhouse_vision.uncertainty import crop_features

        volume = float(self.volume[i])
        extra = {k: float(v[i]) for k, v in (self.extra or {}).items()}
        volume_std = getattr(self, "volume_std", None)
        if volume_std is not None and bool(self.found[i]):  # soft RANSAC: the spread of its hypotheses' volumes
            extra["spread"] = float(volume_std[i]) / max(volume, 1e-12)
        has_ellipsoid = bool(self.found[i]) and bool(torch.isfinite(self.center[i]).all())
        ellipsoid = (
            (self.center[i].numpy(), self.semiaxes[i].numpy(), self.rotation[i].numpy()) if has_ellipsoid else ()
        )
        count = len(points)
        inliers = self.inliers[i, :count].numpy() if has_ellipsoid and bool(self.inliers[i].any()) else None
        return crop_features(points, volume, *ellipsoid, inliers=inliers, extra=extra)

    def __getitem__(self, index) -> EllipsoidFit:
        item = lambda t: None if t is None else {k: v[index] for k, v in t.items()} if isinstance(t, dict) else t[index]
        return type(self)(**{f.name: item(getattr(self, f.name)) for f in fields(self)})

    def to(self, dtype: torch.dtype) -> EllipsoidFit:
        """The same fit with its floating-point fields cast to ``dtype``."""

        def cast(t):
            if isinstance(t, dict):
                return {k: cast(v) for k, v in t.items()}
            return t.to(dtype) if t is not None and t.is_floating_point() else t

        return type(self)(**{f.name: cast(getattr(self, f.name)) for f in fields(self)})

    def cloned(self) -> EllipsoidFit:
        """The same fit in fresh tensors (called outside ``torch.inference_mode``, ordinary tensors that autograd
        and in-place edits accept)."""

        def copy(t):
            if isinstance(t, dict):
                return {k: copy(v) for k, v in t.items()}
            return None if t is None else t.clone()

        return type(self)(**{f.name: copy(getattr(self, f.name)) for f in fields(self)})

    def reasons(self) -> list[str | None]:
        """Per cloud, why nothing was found (None where a fit was)."""
        if self.status is None:
            return [None if ok else "no valid ellipsoid in this crop" for ok in self.found.tolist()]
        return [None if ok else FIT_STATUS[code] for ok, code in zip(self.found.tolist(), self.status.tolist())]


# Why a fitter found nothing, by `EllipsoidFit.status`: the hard fitter's codes (`models.fitter.result`).


@dataclass
class PreparedPoints:
    """Validated, centred and scaled input shared by the fitters.

    ``normalized = (points - centroid) / scale`` with scale the RMS radius of the valid points.
    """

    normalized: Tensor  # (B, N, d), zeros where invalid
    mask: Tensor  # (B, N) valid and finite
    centroid: Tensor  # (B, d)
    scale: Tensor  # (B,)
    num_valid: Tensor  # (B,)
    num_dropped: Tensor  # (B,) NaN/inf points removed
    enough: Tensor  # (B,) at least min_points valid points


def check_points(points: Tensor, mask: Tensor | None, dim: int) -> Tensor:
    """Raise ValueError unless ``points`` is a floating ``(B, N, dim)`` tensor and ``mask`` None or a bool
    ``(B, N)``; returns the mask (all True for None)."""
    if not isinstance(points, Tensor):
        raise ValueError(f"points must be a torch.Tensor of shape (B, N, {dim}), got {type(points).__name__}")
    if points.dim() != 3 or points.shape[-1] != dim:
        raise ValueError(f"points must have shape (B, N, {dim}), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"points must be a floating-point tensor, got dtype {points.dtype}")
    if mask is None:
        return torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    if not isinstance(mask, Tensor) or mask.shape != points.shape[:2] or mask.dtype != torch.bool:
        got = (tuple(mask.shape), mask.dtype) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"mask must be a bool tensor of shape {tuple(points.shape[:2])}, got {got}")
    return mask


def prepare_points(points: Tensor, mask: Tensor | None, dim: int, min_points: int) -> PreparedPoints:
    """Check shapes and dtypes, drop non-finite points and normalise each cloud.

    Args:
        points: ``(B, N, dim)`` floating point, metres.
        mask: ``(B, N)`` bool or None (all valid).
        dim: expected last dimension.
        min_points: clouds with fewer valid points are flagged in ``enough``.
    """
    mask = check_points(points, mask, dim)
    finite = torch.isfinite(points).all(-1)
    num_dropped = (mask & ~finite).sum(1)
    mask = mask & finite
    points = torch.where(mask.unsqueeze(-1), points, torch.zeros_like(points))
    num_valid = mask.sum(1)
    weights = mask.to(points.dtype).unsqueeze(-1)
    centroid = (points * weights).sum(1) / num_valid.clamp_min(1).unsqueeze(-1)
    centred = (points - centroid.unsqueeze(1)) * weights
    scale = (centred.square().sum((1, 2)) / num_valid.clamp_min(1)).sqrt()
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    return PreparedPoints(
        normalized=centred / scale.view(-1, 1, 1),
        mask=mask,
        centroid=centroid,
        scale=scale,
        num_valid=num_valid,
        num_dropped=num_dropped,
        enough=num_valid >= min_points,
    )


def fit_from_normalized(
    coefficients: Tensor,
    prepared: PreparedPoints,
    inliers: Tensor,
    found: Tensor,
    num_hypotheses: Tensor,
    num_valid_hypotheses: Tensor,
) -> EllipsoidFit:
    """Turn coefficients in the normalised frame into an `EllipsoidFit` in the input frame."""
    found = found & is_ellipsoid(coefficients)
    center, semiaxes, rotation = quadric_to_ellipsoid(coefficients)
    scale = prepared.scale
    center = prepared.centroid + center * scale.unsqueeze(-1)
    semiaxes = semiaxes * scale.unsqueeze(-1)
    dim = center.shape[-1]
    volume = quadric_volume(coefficients) * scale**dim
    metric = ellipsoid_to_quadric(center, semiaxes, rotation)
    metric = metric / metric.norm(dim=-1, keepdim=True)
    nan = float("nan")

    def masked(value: Tensor) -> Tensor:
        keep = found.view(-1, *[1] * (value.dim() - 1))
        return torch.where(keep, value, torch.full_like(value, nan))

    inliers = inliers & found.unsqueeze(-1)
    return EllipsoidFit(
        center=masked(center),
        semiaxes=masked(semiaxes),
        rotation=masked(rotation),
        volume=masked(volume),
        coefficients=masked(metric),
        inliers=inliers,
        num_inliers=inliers.sum(-1),
        num_hypotheses=num_hypotheses,
        num_valid_hypotheses=num_valid_hypotheses,
        num_dropped_points=prepared.num_dropped,
        found=found,
    )


def check_positive(name: str, value, allow_none: bool = False) -> None:
    """Raise ValueError naming ``name`` unless ``value`` is a positive finite number (or None when allowed)."""
    if value is None and allow_none:
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")

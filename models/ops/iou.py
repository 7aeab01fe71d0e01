"""Monte-Carlo intersection over union of arbitrary ellipsoids (3D) and ellipses (2D)."""

from __future__ import annotations

import torch
from torch import Tensor

from greenhouse_vision.models.ops.quadric import unit_ball_volume
from greenhouse_vision.models.ops.sampling import sample_in_ellipsoid

__all__ = ["inside_ellipsoid", "ellipsoid_iou", "ellipsoid_iou_grid"]

DEFAULT_IOU_SAMPLES = 40_000


def inside_ellipsoid(points: Tensor, center: Tensor, semiaxes: Tensor, rotation: Tensor) -> Tensor:
    """``(B, S, d)`` points → ``(B, S)`` bool, True inside each batch's ellipsoid ``(center, semiaxes, rotation)``."""
    local = (points - center.unsqueeze(1)) @ rotation  # (B, S, d) coordinates along the axes
    return ((local / semiaxes.unsqueeze(1)) ** 2).sum(-1) <= 1


def ellipsoid_iou(
    center1: Tensor,
    semiaxes1: Tensor,
    rotation1: Tensor,
    center2: Tensor,
    semiaxes2: Tensor,
    rotation2: Tensor,
    num_samples: int = DEFAULT_IOU_SAMPLES,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """IoU of two batches of ellipsoids with its Monte-Carlo standard error.

    Samples uniformly inside each ellipsoid and estimates the intersection as
    ``I = ½[V1·P(x∈E2 | x∈E1) + V2·P(x∈E1 | x∈E2)]``, then ``IoU = I / (V1 + V2 - I)``. With the default
    40 000 samples per ellipsoid the standard error is below 0.004 for any pair.

    Args:
        center1, semiaxes1: ``(B, d)``; rotation1: ``(B, d, d)``; likewise for the second batch.
        num_samples: samples per ellipsoid.
        generator: seeded source of randomness.

    Returns:
        ``iou (B,)`` and ``stderr (B,)``. Rows with non-finite parameters give NaN.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be ≥ 1, got {num_samples}")
    dim = center1.shape[-1]
    params = [center1, semiaxes1, rotation1, center2, semiaxes2, rotation2]
    finite = torch.stack([p.flatten(1).isfinite().all(1) for p in params]).all(0)
    safe = [torch.where(finite.view(-1, *[1] * (p.dim() - 1)), p, _unit_like(p)) for p in params]
    c1, a1, r1, c2, a2, r2 = safe
    volume1 = unit_ball_volume(dim) * a1.prod(-1)
    volume2 = unit_ball_volume(dim) * a2.prod(-1)
    p12 = inside_ellipsoid(sample_in_ellipsoid(c1, a1, r1, num_samples, generator), c2, a2, r2).to(c1.dtype).mean(1)
    p21 = inside_ellipsoid(sample_in_ellipsoid(c2, a2, r2, num_samples, generator), c1, a1, r1).to(c1.dtype).mean(1)
    intersection = 0.5 * (volume1 * p12 + volume2 * p21)
    union = volume1 + volume2 - intersection
    iou = intersection / union
    var_intersection = 0.25 * (volume1**2 * p12 * (1 - p12) + volume2**2 * p21 * (1 - p21)) / num_samples
    d_iou = (volume1 + volume2) / union**2  # dIoU/dI
    stderr = d_iou * var_intersection.sqrt()
    nan = torch.full_like(iou, float("nan"))
    return torch.where(finite, iou, nan), torch.where(finite, stderr, nan)


def _unit_like(param: Tensor) -> Tensor:
    if param.dim() == 3:
        return torch.eye(param.shape[-1], dtype=param.dtype, device=param.device).expand_as(param)
    return torch.ones_like(param)


def ellipsoid_iou_grid(
    center1: Tensor,
    semiaxes1: Tensor,
    rotation1: Tensor,
    center2: Tensor,
    semiaxes2: Tensor,
    rotation2: Tensor,
    resolution: int = 200,
) -> Tensor:
    """Reference IoU of one pair (unbatched ``(d,)`` / ``(d, d)`` inputs) on a regular grid; for tests."""
    dim = center1.shape[-1]
    low = torch.minimum(center1 - semiaxes1.max(), center2 - semiaxes2.max())
    high = torch.maximum(center1 + semiaxes1.max(), center2 + semiaxes2.max())
    axes = [torch.linspace(float(low[i]), float(high[i]), resolution, dtype=center1.dtype) for i in range(dim)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(1, -1, dim)
    in1 = inside_ellipsoid(grid, center1[None], semiaxes1[None], rotation1[None])
    in2 = inside_ellipsoid(grid, center2[None], semiaxes2[None], rotation2[None])
    return (in1 & in2).sum() / (in1 | in2).sum()

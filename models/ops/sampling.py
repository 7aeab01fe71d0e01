"""Seeded, batched random sampling: minimal subsets for RANSAC and points inside ellipsoids."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "sample_subsets",
    "sample_subsets_naive",
    "sample_in_unit_ball",
    "sample_in_ellipsoid",
]


def sample_subsets(
    mask: Tensor,
    num_subsets: int,
    subset_size: int,
    generator: torch.Generator | None = None,
    seeds: Tensor | None = None,
) -> Tensor:
    """Draw ``num_subsets`` subsets of ``subset_size`` distinct valid points per cloud.

    Uses Robert Floyd's algorithm on the compacted valid indices, so memory is O(B·H·K) whatever N is.
    Clouds with fewer than ``subset_size`` valid points get (repeating) indices; callers must check counts.

    Args:
        mask: ``(B, N)`` bool, True for valid points.
        num_subsets: H.
        subset_size: K.
        generator: source of randomness; same generator state, same subsets.
        seeds: ``(B,)`` int64, one seed per cloud instead of ``generator``: each cloud's subsets then depend on
            its own seed and points only, whatever else is in the batch and wherever it stands in it.

    Returns:
        ``(B, H, K)`` int64 indices into N.
    """
    batch, _ = mask.shape
    device = mask.device
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # valid indices first, original order
    count = mask.sum(1).clamp_min(subset_size)  # (B,)
    if seeds is not None:
        if seeds.shape != (batch,):
            raise ValueError(f"seeds must have shape ({batch},), one per cloud, got {tuple(seeds.shape)}")
        uniforms = torch.stack(
            [
                torch.rand(
                    subset_size,
                    num_subsets,
                    generator=torch.Generator(device).manual_seed(int(seed)),
                    device=device,
                    dtype=torch.float64,
                )
                for seed in seeds.tolist()
            ],
            dim=1,
        )  # (K, B, H)
    else:  # one call draws what K calls of (B, H) would, in the same order
        uniforms = torch.rand(subset_size, batch, num_subsets, generator=generator, device=device, dtype=torch.float64)
    # draw j is uniform in [0, upper_j], upper_j = n − K + j (every j at once: the loop below only resolves repeats)
    upper = (count - subset_size).view(1, batch, 1) + torch.arange(subset_size, device=device).view(-1, 1, 1)
    draws = (uniforms * (upper + 1)).long().minimum(upper)  # (K, B, H)
    for j in range(1, subset_size):  # Floyd: a position already taken becomes upper_j, which none can hold yet
        seen = (draws[:j] == draws[j]).any(0)
        draws[j] = torch.where(seen, upper[j], draws[j])
    valid_count = mask.sum(1).view(batch, 1, 1)
    positions = torch.minimum(draws.permute(1, 2, 0), (valid_count - 1).clamp_min(0))
    return order.gather(1, positions.reshape(batch, -1)).view(batch, num_subsets, subset_size)


def sample_subsets_naive(mask: Tensor, num_subsets: int, subset_size: int, generator: torch.Generator | None = None):
    """Reference for `sample_subsets`: one ``randperm`` per subset (slow; for tests)."""
    out = []
    for b in range(mask.shape[0]):
        valid = torch.nonzero(mask[b]).flatten()
        rows = [valid[torch.randperm(valid.numel(), generator=generator)[:subset_size]] for _ in range(num_subsets)]
        out.append(torch.stack(rows))
    return torch.stack(out)


def sample_in_unit_ball(
    shape: tuple[int, ...], dim: int, generator: torch.Generator | None = None, dtype=torch.float32, device=None
) -> Tensor:
    """Uniform samples inside the unit ball, ``shape + (dim,)``."""
    direction = torch.randn(*shape, dim, generator=generator, dtype=dtype, device=device)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    radius = torch.rand(*shape, 1, generator=generator, dtype=dtype, device=device) ** (1.0 / dim)
    return direction * radius


def sample_in_ellipsoid(
    center: Tensor, semiaxes: Tensor, rotation: Tensor, num_samples: int, generator: torch.Generator | None = None
) -> Tensor:
    """Uniform samples inside ellipsoids (ellipses in 2D).

    Args:
        center: ``(B, d)``; semiaxes: ``(B, d)``; rotation: ``(B, d, d)``.

    Returns:
        ``(B, S, d)``.
    """
    batch, dim = center.shape
    unit = sample_in_unit_ball((batch, num_samples), dim, generator, center.dtype, center.device)  # (B, S, d)
    return center.unsqueeze(1) + (unit * semiaxes.unsqueeze(1)) @ rotation.transpose(-1, -2)

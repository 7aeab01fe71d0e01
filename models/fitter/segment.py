"""The crop's central component (the fruit's own points in a crop cut from a detector box) and even subsets.

A k-nearest-neighbour graph linked within ``radius_factor`` × the median nearest-neighbour spacing, its connected
components by label propagation with pointer jumping, ranked by how many points they have near the crop's lateral
centre. Crops over ``max_points`` are segmented on an even subset and each point takes its nearest subset point's
label. Distances in float32 (half the memory; the link radius is a multiple of the spacing, so nothing hinges on
the last bits).
"""

from __future__ import annotations

import math

import numpy as np

from greenhouse_vision.models.fitter.algebra import lower_median


def even_subset(mask: np.ndarray, max_points: int) -> np.ndarray:
    """Every ⌈n / max_points⌉-th valid point, as a mask ``(N,)``."""
    count = int(mask.sum())
    rank = np.cumsum(mask) - 1
    step = max(1, (count + max_points - 1) // max_points)
    return mask & (rank % step == 0)


def _cdist_sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances in float32 from one product (``|a|² + |b|² − 2ab``, clamped, rooted and squared again)."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    left = np.concatenate([-2 * a, (a * a).sum(-1, keepdims=True), np.ones((len(a), 1), np.float32)], -1)
    right = np.concatenate([b, np.ones((len(b), 1), np.float32), (b * b).sum(-1, keepdims=True)], -1)
    with np.errstate(invalid="ignore", over="ignore"):
        return np.sqrt(np.maximum(left @ right.T, np.float32(1e-30))) ** 2


def _link_radius_sq(points: np.ndarray, valid: np.ndarray, radius_factor: float):
    """``(N, N)`` squared distances (self and padding effectively infinite) and the link radius²."""
    far = 1e3 * (1 + np.arange(len(points), dtype=np.float32))
    spots = np.where(valid[:, None], points, far[:, None]).astype(np.float32)
    d2 = _cdist_sq(spots, spots)
    np.fill_diagonal(d2, np.inf)
    nearest = d2.min(-1) if len(points) else np.zeros(0, np.float32)
    spacing = lower_median(nearest[valid].astype(np.float64))
    spacing = np.float32(0.0 if math.isnan(spacing) else spacing)
    return d2, float(spacing * np.float32(radius_factor**2))


def _lateral_window(xy: np.ndarray, valid: np.ndarray, tail: float = 0.05):
    if not valid.any():
        return np.zeros(2), np.zeros(2)
    low, center, high = np.quantile(xy[valid], [tail, 0.5, 1 - tail], axis=0)
    return center, (high - low) / 2


def central_components(
    points: np.ndarray,
    mask: np.ndarray | None = None,
    radius_factor: float = 3.0,
    central_fraction: float = 0.5,
    neighbours: int = 12,
    max_rounds: int = 200,
    max_points: int = 256,
    candidates: int = 1,
) -> np.ndarray:
    """One crop ``(N, 3)``'s central components: masks ``(candidates, N)`` of the connected
    components with the most points near its lateral centre, most first (all-False rows where it has fewer)."""
    return _central_components(
        points, mask, radius_factor, central_fraction, neighbours, max_rounds, max_points, candidates
    )[0]


def _central_components(
    points, mask, radius_factor, central_fraction, neighbours, max_rounds, max_points, candidates
) -> tuple[np.ndarray, float]:
    """`central_components` and the link radius² it used (so that a subset's caller need not compute it again)."""
    points = np.asarray(points, dtype=np.float64)
    valid = np.ones(len(points), bool) if mask is None else np.asarray(mask, bool).copy()
    valid &= np.isfinite(points).all(-1)
    count = len(points)
    if count > max_points:
        thin = even_subset(valid, max_points)
        order = np.argsort(~thin, kind="stable")[:max_points]
        subset, in_subset = points[order], thin[order]
        kept, radius_sq = _central_components(
            subset, in_subset, radius_factor, central_fraction, neighbours, max_rounds, max_points, candidates
        )
        spots = np.where(in_subset[:, None], np.nan_to_num(subset), 1e6)
        d2 = _cdist_sq(np.nan_to_num(points), spots)
        nearest = d2.argmin(-1)
        close = d2[np.arange(count), nearest] <= radius_sq
        return (valid & close)[None] & kept[:, nearest], radius_sq
    d2, radius_sq = _link_radius_sq(points, valid, radius_factor)
    k = min(neighbours, count - 1) if count > 1 else 1
    if count <= 1:
        index, linked = np.zeros((count, 1), np.int64), np.zeros((count, 1), bool)
    else:
        index = np.argpartition(d2, k - 1, axis=-1)[:, :k]  # the k nearest (their order does not matter)
        linked = (np.take_along_axis(d2, index, -1) <= radius_sq) & valid[:, None]
    flat = np.where(linked, index, np.arange(count)[:, None]).reshape(-1)
    labels = np.arange(count)
    for _ in range(max_rounds):
        pulled = labels[flat].reshape(count, -1).min(-1) if count else labels
        pushed = labels.copy()
        np.minimum.at(pushed, flat, np.repeat(labels, flat.size // max(count, 1)))
        updated = np.minimum(pulled, pushed)
        updated = updated[updated]  # pointer jumping
        if np.array_equal(updated, labels):
            break
        labels = updated
    return _pick(labels, valid, points, central_fraction, candidates), radius_sq


def _pick(labels, valid, points, central_fraction: float, candidates: int) -> np.ndarray:
    count = len(labels)
    sizes = np.bincount(labels, weights=valid, minlength=count).astype(np.int64)
    center, half = _lateral_window(points[:, :2], valid)
    near = valid & (np.abs(np.nan_to_num(points[:, :2]) - center) <= central_fraction * half).all(-1)
    central = np.bincount(labels[near], minlength=count).astype(np.int64)  # central points per label
    score = np.where(central > 0, central * (count + 1) + sizes, 0)  # most central first, then the bigger
    if score.max(initial=0) <= 0:
        score = sizes
    chosen = np.argsort(-score, kind="stable")[: min(candidates, count)]
    masks = valid[None] & (labels[None] == chosen[:, None]) & (score[chosen] > 0)[:, None]
    if len(masks) < candidates:
        masks = np.concatenate([masks, np.zeros((candidates - len(masks), count), bool)])
    return masks

"""The fruit's own points in a crop cut from a detector box: the connected component that fills its centre.

A box holds the fruit and whatever else the camera saw through it: the board behind (centimetres deeper), a leaf
in front, part of a neighbour. Points closer than ``radius_factor`` × the crop's median nearest-neighbour spacing
are linked; the components of that graph are the surfaces, and the fruit is the one with the most points in the
crop's lateral centre (the box is centred on the fruit; the board behind it can be bigger, a ring around the
fruit's shadow, but holds few of the centre's points).
"""

from __future__ import annotations

import torch
from torch import Tensor

from greenhouse_vision.models.ops.sampling import even_subset

__all__ = ["central_component", "central_component_naive", "central_components"]


def _link_radius_sq(points: Tensor, valid: Tensor, radius_factor: float) -> tuple[Tensor, Tensor]:
    """Squared distances ``(B, N, N)`` in float32 (a point to itself and to or from padding: effectively
    infinite) and each cloud's link radius², ``(B,)``."""
    far = 1e3 * (1 + torch.arange(points.shape[1], device=points.device, dtype=torch.float32))  # distinct, far
    spots = torch.where(valid.unsqueeze(-1), points.float(), far.view(1, -1, 1))
    d2 = torch.cdist(spots, spots, compute_mode="use_mm_for_euclid_dist").square_()  # (B, N, N): one product
    d2.diagonal(dim1=1, dim2=2).fill_(torch.inf)
    nearest = d2.amin(-1)  # (B, N)
    spacing = torch.where(valid, nearest, torch.nan).nanmedian(1).values  # (B,) squared
    return d2, spacing.nan_to_num(0.0) * radius_factor**2


# the (B, rows, M) distance block `_nearest` takes at a time: small enough to stay in cache (one block of every
# point at once is 4·B·N·M bytes: 112 MB for 14 crops of 7 800 points, and four passes over it cost 5× the math)
NEAREST_BLOCK = 1 << 20


def _nearest(points: Tensor, spots: Tensor) -> tuple[Tensor, Tensor]:
    """Each point's distance to its nearest spot and that spot's index, ``(B, N)`` each: ``torch.cdist(points,
    spots).min(-1)`` to the bit (the same ``|a|² + |b|² − 2ab`` product, clamped at 0; the root taken of the
    minimum alone), block by block of rows."""
    batch, count, _ = points.shape
    norm, spot_norm = points.square().sum(-1, keepdim=True), spots.square().sum(-1, keepdim=True)
    left = torch.cat([points.mul(-2), norm, torch.ones_like(norm)], -1)  # (B, N, 5)
    right = torch.cat([spots, torch.ones_like(spot_norm), spot_norm], -1).transpose(1, 2)  # (B, 5, M)
    rows = max(1, NEAREST_BLOCK // max(1, batch * spots.shape[1]))
    block = points.new_empty(batch, min(rows, count), spots.shape[1])
    value = points.new_empty(batch, count)
    index = torch.empty(batch, count, dtype=torch.long, device=points.device)
    for start in range(0, count, rows):
        stop = min(count, start + rows)
        product = torch.bmm(left[:, start:stop], right, out=block[:, : stop - start])
        torch.min(product, -1, out=(value[:, start:stop], index[:, start:stop]))
    return value.clamp_min_(0).sqrt_(), index


def _pick(labels: Tensor, valid: Tensor, points: Tensor, central_fraction: float, candidates: int = 1) -> Tensor:
    """Per cloud, the ``candidates`` components with the most points within ``central_fraction`` of the crop's
    lateral half-size of its centre (ties: the bigger first; the biggest overall when none has such a point), as
    masks ``(B, k, N)`` (an all-False mask where a cloud has fewer components)."""
    batch, count = labels.shape
    sizes = torch.zeros(batch, count, dtype=torch.long, device=labels.device)
    sizes.scatter_add_(1, labels, valid.long())  # (B, N): points per component label
    center, half = _lateral_window(points[..., :2], valid)
    xy = points[..., :2]
    near = valid & ((xy - center.unsqueeze(1)).abs() <= central_fraction * half.unsqueeze(1)).all(-1)  # (B, N)
    central = torch.zeros(batch, count, dtype=torch.long, device=labels.device)
    central = central.scatter_add(1, labels, near.long())  # (B, N): central points per label
    # most central points first, then the bigger: the board's ring around the fruit's shadow is bigger than the
    # fruit but holds few of the window's points
    score = torch.where(central > 0, central * (count + 1) + sizes, torch.zeros_like(sizes))
    score = torch.where(score.amax(1, keepdim=True) > 0, score, sizes)
    top, chosen = score.topk(min(candidates, count), dim=1)  # (B, k): the winning labels, most central first
    masks = valid.unsqueeze(1) & (labels.unsqueeze(1) == chosen.unsqueeze(-1)) & (top > 0).unsqueeze(-1)
    if masks.shape[1] < candidates:
        masks = torch.cat([masks, masks.new_zeros(batch, candidates - masks.shape[1], count)], dim=1)
    return masks


def _lateral_window(xy: Tensor, valid: Tensor, tail: float = 0.05) -> tuple[Tensor, Tensor]:
    """Each crop's lateral centre ``(B, 2)`` (the median of its points) and half-extent ``(B, 2)`` (half its 5–95 %
    range): robust to the few flying pixels and speckles far off the box that would move a bounding box's centre
    off the fruit."""
    spots = torch.where(valid.unsqueeze(-1), xy, torch.full_like(xy, torch.nan)).transpose(1, 2)  # (B, 2, N)
    levels = torch.tensor([tail, 0.5, 1 - tail], dtype=spots.dtype, device=spots.device)
    low, center, high = spots.nanquantile(levels, dim=-1).nan_to_num(0.0)  # each (B, 2)
    return center, (high - low) / 2


def _edges(points: Tensor, valid: Tensor, radius_factor: float, neighbours: int) -> tuple[Tensor, Tensor]:
    """Each valid point's up to ``neighbours`` nearest valid points within the link radius: indices ``(B, N, k)``
    and a bool ``(B, N, k)`` saying which are links (edges are used both ways)."""
    d2, radius_sq = _link_radius_sq(points, valid, radius_factor)
    k = min(neighbours, points.shape[1] - 1) if points.shape[1] > 1 else 1
    nearest, index = d2.topk(k, dim=-1, largest=False)  # (B, N, k)
    linked = (nearest <= radius_sq.view(-1, 1, 1)) & valid.unsqueeze(-1)
    return index, linked


def central_component(
    points: Tensor,
    mask: Tensor | None = None,
    radius_factor: float = 3.0,
    central_fraction: float = 0.5,
    neighbours: int = 12,
    max_rounds: int = 200,
    max_points: int = 256,
) -> Tensor:
    """Mask ``(B, N)`` of each crop's fruit: the connected component with the most points near its lateral
    centre (the first of `central_components`; the arguments are theirs)."""
    return central_components(points, mask, radius_factor, central_fraction, neighbours, max_rounds, max_points)[:, 0]


def central_components(
    points: Tensor,
    mask: Tensor | None = None,
    radius_factor: float = 3.0,
    central_fraction: float = 0.5,
    neighbours: int = 12,
    max_rounds: int = 200,
    max_points: int = 256,
    candidates: int = 1,
) -> Tensor:
    """Masks ``(B, k, N)`` of each crop's ``candidates`` connected components with the most points near its
    lateral centre, most first (ties: the bigger): the fruit, and what to try when the first is a leaf or the board.

    The graph links each point to those of its ``neighbours`` nearest that lie within ``radius_factor`` × the
    crop's median nearest-neighbour distance (both ways); components come from min-label propagation with
    pointer jumping.

    Args:
        points: ``(B, N, 3)`` metres (memory O(B·N²) for the one distance matrix: fine for crops of a few
            thousand points).
        mask: ``(B, N)`` valid points (default all).
        radius_factor: the link radius in median nearest-neighbour distances.
        central_fraction: the central window: points within this fraction of the crop's lateral half-extent of
            its lateral centre; components are ranked by their points in it (none in it: not a candidate).
        neighbours: links per point considered (k of the kNN graph).
        max_rounds: propagation rounds at most (it stops as soon as no label changes).
        max_points: larger crops are segmented on an even subset of this many points, every other point joining
            its nearest subset point when it lies within the link radius of it (memory and time stay bounded).

        candidates: components returned per crop (all-False masks where a crop has fewer).

    Returns:
        ``(B, candidates, N)`` bool, each a subset of ``mask``.
    """
    valid = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device) if mask is None else mask
    valid = valid & torch.isfinite(points).all(-1)
    if points.shape[1] > max_points:  # large crops: components of an even subset, then each point joins its nearest
        thin = even_subset(valid, max_points)
        order = torch.argsort((~thin).to(torch.int8), dim=1, stable=True)[:, :max_points]  # (B, M)
        subset = points.gather(1, order.unsqueeze(-1).expand(-1, -1, 3))
        kept = central_components(
            subset,
            thin.gather(1, order),
            radius_factor,
            central_fraction,
            neighbours,
            max_rounds,
            candidates=candidates,
        )  # (B, k, M)
        in_subset = thin.gather(1, order)  # (B, M): padding of the subset moved far away instead of masked
        spots = torch.where(in_subset.unsqueeze(-1), subset.float(), torch.full_like(subset, 1e6, dtype=torch.float32))
        distance, nearest = _nearest(torch.nan_to_num(points.float()), spots)  # (B, N): its nearest subset point
        _, radius_sq = _link_radius_sq(subset, in_subset, radius_factor)
        close = distance.square() <= radius_sq.unsqueeze(1)
        joined = kept.gather(2, nearest.unsqueeze(1).expand(-1, kept.shape[1], -1))  # (B, k, N)
        return (valid & close).unsqueeze(1) & joined
    batch, count = valid.shape
    index, linked = _edges(points, valid, radius_factor, neighbours)
    own_index = torch.arange(count, device=points.device).view(1, -1, 1).expand_as(index)
    flat = torch.where(linked, index, own_index).reshape(batch, -1)  # a non-link points back at the point itself
    labels = torch.arange(count, device=points.device, dtype=torch.int32).expand(batch, -1).clone()  # (B, N)
    for _ in range(max_rounds):
        pulled = labels.gather(1, flat).view(batch, count, -1).amin(-1)  # the smallest label among its links
        pushed = labels.scatter_reduce(1, flat, labels.repeat_interleave(flat.shape[1] // count, 1), reduce="amin")
        updated = torch.minimum(pulled, pushed)  # both include the point's own label
        updated = updated.gather(1, updated.long())  # pointer jumping
        if torch.equal(updated, labels):
            break
        labels = updated
    return _pick(labels.long(), valid, points, central_fraction, candidates)


def central_component_naive(
    points: Tensor,
    mask: Tensor | None = None,
    radius_factor: float = 3.0,
    central_fraction: float = 0.5,
    neighbours: int = 12,
) -> Tensor:
    """`central_component` by breadth-first search over the same links, one crop at a time (for tests)."""
    valid = torch.ones(points.shape[:2], dtype=torch.bool) if mask is None else mask
    valid = valid & torch.isfinite(points).all(-1)
    index, linked = _edges(points, valid, radius_factor, neighbours)
    labels = torch.arange(points.shape[1]).expand(points.shape[0], -1).clone()
    for b in range(points.shape[0]):
        adjacency = {i: set() for i in range(points.shape[1])}
        for i in range(points.shape[1]):
            for j, link in zip(index[b, i].tolist(), linked[b, i].tolist()):
                if link:
                    adjacency[i].add(j)
                    adjacency[j].add(i)
        seen = set()
        for start in range(points.shape[1]):
            if start in seen or not bool(valid[b, start]):
                continue
            queue, members = [start], []
            seen.add(start)
            while queue:
                node = queue.pop()
                members.append(node)
                for other in adjacency[node] - seen:
                    seen.add(other)
                    queue.append(other)
            labels[b, members] = min(members)
    return _pick(labels, valid, points, central_fraction)[:, 0]

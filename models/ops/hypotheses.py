"""Hypothesis operations of the RANSAC fitters: semi-axis filters, residuals, scoring, inliers and refits.

All batched over clouds B, hypotheses H (or a few candidates L) and points N, in the normalised frame of
`models.ellipsoid.prepare_points`. Each has a slow ``_naive`` twin below it (a Python loop per hypothesis, with
eigen-decompositions where the fast op uses closed-form invariants) that the tests hold it to.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from greenhouse_vision.models.ops.quadric import (
    coefficients_to_matrix,
    constant_cache,
    dim_from_coefficients,
    eigenvalue_range_from_invariants,
    ellipsoid_from_invariants,
    gradient_norm_quadric,
    matrix_to_coefficients,
    monomials,
    shape_invariants,
)

__all__ = [
    "axis_filter",
    "axis_filter_naive",
    "cloud_spread",
    "crop_window",
    "extent_filter",
    "extent_filter_naive",
    "far_design",
    "geometric_refine",
    "inlier_mask",
    "RayNoise",
    "ray_noise",
    "refit_weights",
    "roundness_shrink",
    "sampson_weights",
    "scale_along",
    "score_hypotheses",
    "score_hypotheses_naive",
    "silhouette_bound",
    "squared_residuals",
    "squared_residuals_naive",
    "weighted_refit",
    "weighted_refit_naive",
]


def axis_filter(
    coefficients: Tensor,
    spread: Tensor,
    scale: Tensor,
    max_axis_ratio: float,
    max_axis_factor: float,
    min_semiaxis: float | None,
    max_semiaxis: float | None,
    extent: tuple[Tensor, ...] | None = None,
) -> Tensor:
    """Real ellipsoids whose semi-axes pass the thesis's filters (closed forms: no LU or eigensolver; float64).

    Args:
        coefficients: ``(B, H, P)`` in the normalised frame.
        spread: ``(B,)`` largest bounding-box side of the normalised cloud.
        scale: ``(B,)`` metres per normalised unit, for the optional metric size bounds.
        extent: `silhouette_bound`'s tensors: also `extent_filter`'s bound (ellipsoids only), from the same
            invariants.

    Returns:
        ``(B, H)`` bool.
    """
    dim = dim_from_coefficients(coefficients)
    unit, invariants, valid, radius_sq = _unit_invariants(coefficients, dim)
    trace, minors, det_shape = invariants[:3]
    low, high = eigenvalue_range_from_invariants(trace, minors, det_shape, dim)
    largest = (radius_sq / low).clamp_min(0).sqrt()
    smallest = (radius_sq / high).clamp_min(0).sqrt()
    valid = valid & (largest <= max_axis_ratio * smallest) & (largest <= max_axis_factor * spread.unsqueeze(-1))
    if min_semiaxis is not None:
        valid = valid & (smallest * scale.unsqueeze(-1) >= min_semiaxis)
    if max_semiaxis is not None:
        valid = valid & (largest * scale.unsqueeze(-1) <= max_semiaxis)
    if extent is not None and dim == 3:
        valid = valid & _silhouette_fits(unit, invariants, radius_sq, extent)
    return valid & torch.isfinite(largest)


def _unit_invariants(coefficients: Tensor, dim: int):
    """One set of invariants, in float64, for the ellipsoid test, the centre's value, the eigenvalue range and the
    silhouette: those of the unit-norm coefficients (the semi-axes do not depend on the scale), signed so that
    tr A ≥ 0. A non-finite coefficient makes the unit-norm ones NaN, so every test fails for it. Returns the unit
    coefficients, `shape_invariants`, the ellipsoid test and −f(centre)."""
    coefficients = coefficients.double()
    norm = coefficients.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(coefficients.dtype).tiny)
    sign = torch.where(coefficients[..., :dim].sum(-1, keepdim=True) < 0, -norm, norm)
    unit = coefficients / sign
    invariants = shape_invariants(unit)
    valid = ellipsoid_from_invariants(invariants, True, dim)  # is_ellipsoid
    det_shape, det_form = invariants[2:4]
    radius_sq = -det_form / torch.where(valid, det_shape, torch.ones_like(det_shape))  # -f(centre)
    return unit, invariants, valid, radius_sq


def silhouette_bound(centroid: Tensor, scale: Tensor, window: Tensor, max_extent: float) -> tuple[Tensor, ...]:
    """`extent_filter`'s bound in the normalised frame, computed once per fit for `axis_filter`'s ``extent``:
    the centroid's depth ``(B, 1)``, the scale ``(B, 1)``, ``(max_extent·window / 2·scale)²`` ``(B, 1, 2)`` and
    whether the cloud has no window ``(B, 1)``."""
    scale = scale.double().unsqueeze(-1)
    limit = (max_extent * window.double() / (2 * scale)).square().unsqueeze(1)
    return centroid[:, 2:3].double(), scale, limit, torch.isinf(window).any(-1, keepdim=True)


@constant_cache
def _minor_index(device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """adj(A)ₓₓ = a_yy a_zz − a_yz², adj(A)_yy = a_xx a_zz − a_xz² (coefficients x², y², z², xy, xz, yz, ...)."""
    return tuple(torch.tensor(index, device=device) for index in ([1, 0], [2, 2], [5, 4]))


def _silhouette_fits(unit, invariants, radius_sq, bound) -> Tensor:
    """``(B, H)``: the ellipsoids' silhouettes within the bound (`silhouette_bound`; all True for a cloud without
    a window). The half-extent² along x is r²·(A⁻¹)ₓₓ = r²·adj(A)ₓₓ / det A and the centre −adj(A)(b/2) / det A,
    both from `shape_invariants` of the unit coefficients; compared squared: (2·scale·half / depth)² ≤ limit²."""
    depth0, scale, limit, unbounded = bound
    det_shape, adj_p = invariants[2], invariants[4]
    first, second, cross = _minor_index(unit.device)
    minors = unit.index_select(-1, first) * unit.index_select(-1, second) - 0.25 * unit.index_select(-1, cross).square()
    half_sq = minors * (radius_sq / det_shape).unsqueeze(-1)  # (B, H, 2), normalised units²
    depth = depth0 - scale * adj_p[..., 2] / det_shape  # (B, H): the centre's depth, metres
    fits = (half_sq <= limit * depth.square().unsqueeze(-1)).all(-1) & (depth > MIN_DEPTH)
    return fits | unbounded


# A crop is in a camera's frame (and its angular window means something) when its 1 % depth quantile is beyond this;
# an ellipsoid's centre nearer than it has no angular extent (metres).
MIN_DEPTH = 0.05
WINDOW_TAIL = 0.01  # the crop's angular window spans its points' 1–99 % range


def crop_window(points: Tensor, mask: Tensor, tail: float = WINDOW_TAIL) -> Tensor:
    """Each crop's angular extent as the camera saw it: the ``tail``–``1 − tail`` range of its points' ``x/z`` and
    ``y/z`` (a detector's box or mask, less a few flying pixels), ``(B, 2)`` float64; inf where the crop is not in
    front of a camera (its ``tail`` depth quantile within `MIN_DEPTH`, e.g. an object-centred frame) or has no
    valid point."""
    valid = mask & torch.isfinite(points).all(-1)
    spots = points.double()
    depth = torch.where(valid, spots[..., 2], torch.nan)  # (B, N)
    angles = spots[..., :2] / depth.unsqueeze(-1)  # (B, N, 2); NaN off the mask
    levels = torch.tensor([tail, 1 - tail], dtype=torch.float64, device=points.device)
    low, high = angles.transpose(1, 2).nanquantile(levels, dim=-1)  # each (B, 2)
    near = depth.nanquantile(tail, dim=-1)  # (B,)
    usable = (near > MIN_DEPTH) & torch.isfinite(high - low).all(-1)
    return torch.where(usable.unsqueeze(-1), high - low, torch.inf)


def extent_filter(coefficients: Tensor, centroid: Tensor, scale: Tensor, window: Tensor, max_extent: float) -> Tensor:
    """Ellipsoids whose silhouette, seen from the camera at the origin, is at most ``max_extent`` × the crop's
    angular window wide and tall: the box (or mask) a crop was cut from bounds the fruit, so a hypothesis spanning
    the fruit and its neighbour, or a leaf's wide shell, is not one. float64, closed forms (`axis_filter` takes the
    same bound as its ``extent``, from the invariants it computes anyway).

    Args:
        coefficients: ``(B, H, P)`` ellipsoids in the normalised frame (``P = 10``).
        centroid, scale: ``(B, 3)``, ``(B,)``: the normalisation (metres = centroid + scale · normalised).
        window: ``(B, 2)`` the crops' angular widths (`crop_window`; inf: no bound).
        max_extent: the factor.

    Returns:
        ``(B, H)`` bool (every hypothesis of a cloud whose window is inf passes; a hypothesis that is not an
        ellipsoid, or whose centre is within `MIN_DEPTH` of the camera, fails where the window is finite).
    """
    unit, invariants, valid, radius_sq = _unit_invariants(coefficients, 3)
    fits = _silhouette_fits(unit, invariants, radius_sq, silhouette_bound(centroid, scale, window, max_extent))
    return (valid & fits) | torch.isinf(window).any(-1, keepdim=True)


class RayNoise(NamedTuple):
    """A depth camera's noise for the residuals: along each point's ray from the camera, growing at grazing angles.

    ``origin (B, d)``: the camera centre in the frame of the design's points (``−centroid / scale`` in the
    normalised frame, zeros in the camera's own); ``use (B,)``: the clouds in a camera frame (the others keep the
    Sampson distance); ``grazing`` g: the ray error grows as ``1 + g (1/cos θ − 1)`` with the incidence θ (1: its
    component along the normal is the same everywhere, and the residual is the Sampson distance); ``lateral`` λ:
    the error across the ray over the one along it. The residual is the Mahalanobis distance to first order,
    ``r² = f² (1 + λ²) / (‖∇f‖² ((cos θ + g (1 − cos θ))² + λ²))``: the Sampson distance where the ray meets the
    surface head on, larger where it grazes it (a small step of the surface there is a long step along the ray).
    """

    origin: Tensor
    use: Tensor
    grazing: float
    lateral: float


def ray_noise(origin: Tensor, use: Tensor, grazing: float, lateral: float) -> RayNoise | None:
    """A `RayNoise`, or None where it is the Sampson distance anyway (``grazing`` 1 or no cloud in a camera frame)."""
    if grazing >= 1.0 or not bool(use.any()):
        return None
    return RayNoise(origin, use, float(grazing), float(lateral))


def _ray_quadrics(coefficients: Tensor, origin: Tensor) -> tuple[Tensor, Tensor]:
    """Coefficients of ``∇f(x)·(x − o)`` ``(B, H, 10)`` and of ``‖x − o‖²`` ``(B, 1, 10)``, both quadrics in x:
    with ``f = xᵀAx + bᵀx + c``, ``∇f·(x − o) = 2xᵀAx + (b − 2Ao)ᵀx − bᵀo`` (ellipsoids only)."""
    o = origin.to(coefficients.dtype).unsqueeze(1)  # (B, 1, 3)
    a11, a22, a33, d, e, f, g, h, i, _ = coefficients.unbind(-1)
    ox, oy, oz = o.unbind(-1)
    linear = [
        g - (2 * a11 * ox + d * oy + e * oz),
        h - (d * ox + 2 * a22 * oy + f * oz),
        i - (e * ox + f * oy + 2 * a33 * oz),
    ]
    constant = -(g * ox + h * oy + i * oz)
    projection = torch.cat([2 * coefficients[..., :6], torch.stack([*linear, constant], dim=-1)], dim=-1)
    ones = torch.ones_like(o)
    distance = torch.cat([ones, torch.zeros_like(o), -2 * o, o.square().sum(-1, keepdim=True)], dim=-1)
    return projection, distance


def _ray_denominator(grad_sq: Tensor, projection: Tensor, distance_sq: Tensor, ray: RayNoise) -> Tensor:
    """``‖∇f‖² ((cos θ + g (1 − cos θ))² + λ²) / (1 + λ²)`` (``(B, H, N)``), ``‖∇f‖²`` for clouds not in use."""
    tiny = torch.finfo(grad_sq.dtype).tiny
    cos = (projection.abs() / (grad_sq * distance_sq).clamp_min(tiny).sqrt()).clamp_max(1.0)
    normal = cos + ray.grazing * (1 - cos)
    lateral_sq = ray.lateral**2
    denominator = grad_sq * (normal.square() + lateral_sq) / (1 + lateral_sq)
    return torch.where(ray.use.view(-1, 1, 1), denominator, grad_sq)


def _ray_terms(design: Tensor, coefficients: Tensor, ray: RayNoise) -> tuple[Tensor, Tensor]:
    """``f`` and the ray-noise denominator ``(B, H, N)`` of every hypothesis at every point."""
    num = coefficients.shape[1]
    projection, distance = _ray_quadrics(coefficients, ray.origin)
    stacked = torch.cat([coefficients, gradient_norm_quadric(coefficients), projection, distance], dim=1)
    values = stacked @ design.transpose(1, 2)  # (B, 3H + 1, N)
    value, grad_sq, along = values[:, :num], values[:, num : 2 * num], values[:, 2 * num : 3 * num]
    return value, _ray_denominator(grad_sq, along, values[:, 3 * num :], ray)


def squared_residuals(
    design: Tensor, coefficients: Tensor, residual: str, min_gradient_sq: float = 0.0, ray: RayNoise | None = None
) -> Tensor:
    """Squared residuals of all points to all hypotheses from one matrix product.

    Args:
        design: ``(B, N, P)`` monomials of the (normalised) points.
        coefficients: ``(B, H, P)``.
        residual: ``"sampson"`` (``f²/‖∇f‖²``) or ``"algebraic"`` (``f²`` for unit-norm coefficients).
        min_gradient_sq: floor of ``‖∇f‖²`` (the differentiable mode needs one well above 0 for finite gradients).
        ray: a depth camera's noise (`RayNoise`) for the Sampson residual; None: isotropic.

    Returns:
        ``(B, H, N)``.
    """
    num_hypotheses = coefficients.shape[1]
    if residual == "sampson" and ray is not None:
        value, denominator = _ray_terms(design, coefficients, ray)
        return value.square() / denominator.clamp_min(max(min_gradient_sq, torch.finfo(value.dtype).tiny))
    if residual == "sampson":
        stacked = torch.cat([coefficients, gradient_norm_quadric(coefficients)], dim=1)  # (B, 2H, P)
        values = stacked @ design.transpose(1, 2)  # (B, 2H, N)
        value, grad_sq = values[:, :num_hypotheses], values[:, num_hypotheses:]
        return value.square() / grad_sq.clamp_min(max(min_gradient_sq, torch.finfo(values.dtype).tiny))
    unit = coefficients / coefficients.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(coefficients.dtype).tiny)
    return (unit @ design.transpose(1, 2)).square()  # (B, H, N)


def score_hypotheses(
    design: Tensor,
    coefficients: Tensor,
    threshold_sq: Tensor,
    residual: str,
    buffer: Tensor | None = None,
    marginal: bool = False,
    ray: RayNoise | None = None,
) -> tuple[Tensor, Tensor]:
    """Inlier count of every hypothesis and the score that breaks its ties by residual sum.

    One batched matrix product gives ``f`` and ``τ²‖∇f‖²`` for all hypotheses and points; the rest are in-place
    passes over that product (allocation, not arithmetic, dominates on CPU): ``s = min(r²/τ², 1)``, then
    ``Σs`` and ``Σ⌊s⌋`` (the outliers). Padded points must sit far away (see `far_design`), so no mask is needed.

    Args:
        design: ``(B, N, P)`` monomials of the normalised points, padding replaced by far points.
        coefficients: ``(B, H, P)``.
        threshold_sq: ``(B,)`` squared threshold in normalised units.
        buffer: optional flat scratch tensor with at least ``B·2H·N`` elements, reused across calls.
        marginal: score without a hand-set threshold: ``τ`` is then the largest noise scale considered, and the
            key is MSAC's score averaged over a uniform prior on the threshold in ``(0, τ]`` (σ-consensus in the
            spirit of MAGSAC, in closed form): a point at ``u = |r|/τ < 1`` adds ``(1 − u)²``, so points near the
            surface count most whatever the noise, and no point beyond ``τ`` counts.
        ray: a depth camera's noise (`RayNoise`) for the Sampson residual; None: isotropic.

    Returns:
        ``key (B, H)`` float64 = count − Σ_inliers (r²/τ²) / N, so ordering by key is ordering by count, then
        by the smaller residual sum (``marginal``: ``Σ (1 − u)²₊``); ``count (B, H)``, points with ``|r| < τ``.
    """
    batch, num_points, _ = design.shape
    num_hypotheses = coefficients.shape[1]
    coefficients = coefficients.to(design.dtype)
    tiny = torch.finfo(design.dtype).tiny
    if residual == "sampson" and ray is not None:  # the ray terms need a product of their own per hypothesis
        value, denominator = _ray_terms(design, coefficients, ray)
        scaled = value.square_().div_(denominator.mul_(threshold_sq.view(-1, 1, 1).to(design.dtype)))
        return _keys(scaled.clamp_max_(1.0), num_points, marginal)
    if residual == "sampson":
        gradient = gradient_norm_quadric(coefficients) * threshold_sq.view(-1, 1, 1).to(design.dtype)
        stacked = torch.cat([coefficients, gradient], dim=1)  # (B, 2H, P)
    else:
        norm = coefficients.norm(dim=-1, keepdim=True).clamp_min(tiny)
        stacked = coefficients / (norm * threshold_sq.sqrt().view(-1, 1, 1).to(design.dtype))  # (B, H, P)
    shape = (batch, stacked.shape[1], num_points)
    if buffer is None or buffer.numel() < math.prod(shape):
        values = torch.empty(shape, dtype=design.dtype, device=design.device)
    else:
        values = buffer[: math.prod(shape)].view(shape)
    torch.bmm(stacked, design.transpose(1, 2), out=values)  # (B, 2H, N)
    scaled = values[:, :num_hypotheses]
    scaled.mul_(scaled)
    if residual == "sampson":
        scaled.div_(values[:, num_hypotheses:])
    scaled.clamp_max_(1.0)  # s = min(r²/τ², 1)
    return _keys(scaled, num_points, marginal)


def _keys(scaled: Tensor, num_points: int, marginal: bool) -> tuple[Tensor, Tensor]:
    """`score_hypotheses`' keys and counts from ``s = min(r²/τ², 1)`` ``(B, H, N)`` (overwritten)."""
    if marginal:
        # ∫₀^τ min(r²/t², 1) dt/τ = 2u − u² for u = |r|/τ < 1 (1 beyond): the key is Σ 1 − that = Σ (1 − u)²
        # int32 accumulation: summing a (B, H, N) bool as int64 allocates an int64 copy, 10× the whole pass
        outliers = (scaled == 1.0).sum(-1, dtype=torch.int32).double()
        key = scaled.sqrt_().sub_(1.0).square_().sum(-1).double()
        return key, (num_points - outliers).long()
    total = scaled.sum(-1).double()
    outliers = scaled.floor_().sum(-1).double()
    count = num_points - outliers
    key = count - (total - outliers) / num_points
    return key, count.long()


def inlier_mask(
    design: Tensor, coefficients: Tensor, threshold_sq: Tensor, residual: str, ray: RayNoise | None = None
) -> Tensor:
    """``(B, H, N)`` bool: residual below the threshold (padding, placed far away, never is)."""
    residual_sq = squared_residuals(design, coefficients.to(design.dtype), residual, ray=ray)
    return residual_sq < threshold_sq.view(-1, 1, 1).to(design.dtype)


def refit_weights(
    design: Tensor,
    coefficients: Tensor,
    threshold_sq: Tensor,
    residual: str,
    marginal: bool,
    ray: RayNoise | None = None,
) -> Tensor:
    """`sampson_weights` of each candidate's inliers ``(B, L, N)`` from one product: inliers are the points with
    ``r² < τ²``, or (``marginal``) every point weighted by its share ``(1 − |r|/τ)₊`` of the marginal score. With
    ``ray`` the weights divide by the ray noise's denominator instead of ``‖∇f‖²``."""
    coefficients = coefficients.to(design.dtype)
    num = coefficients.shape[1]
    tiny = torch.finfo(design.dtype).tiny
    if residual == "sampson" and ray is not None:
        value, grad_sq = _ray_terms(design, coefficients, ray)  # grad_sq: the denominator, as it is used below
    else:
        values = torch.cat([coefficients, gradient_norm_quadric(coefficients)], dim=1) @ design.transpose(1, 2)
        value, grad_sq = values[:, :num], values[:, num:]
    if residual == "sampson":
        residual_sq = value.square() / grad_sq.clamp_min(tiny)
    else:
        residual_sq = (value / coefficients.norm(dim=-1, keepdim=True).clamp_min(tiny)).square()
    ratio = residual_sq / threshold_sq.view(-1, 1, 1).to(design.dtype)
    weight = (1.0 - ratio.clamp_max(1.0).sqrt()) if marginal else (ratio < 1).to(design.dtype)
    typical = (grad_sq * weight).sum(-1, keepdim=True) / weight.sum(-1, keepdim=True).clamp_min(1)
    return weight / torch.maximum(grad_sq, 1e-3 * typical.clamp_min(1e-12))


def far_design(normalized: Tensor, mask: Tensor) -> Tensor:
    """Monomials ``(B, N, P)`` of normalised points ``(B, N, d)`` with padding (``mask (B, N)`` False) moved 1000
    units away.

    For any hypothesis that passes the axis filters (ratio ≤ max_axis_ratio, size ≤ a few units) such a point has
    a Sampson and algebraic residual in the hundreds, so it is never an inlier and scoring needs no mask.
    """
    far = torch.full_like(normalized, 1e3)
    return monomials(torch.where(mask.unsqueeze(-1), normalized, far))


def weighted_refit(design: Tensor, weights: Tensor, ridge: float = 0.0) -> tuple[Tensor, Tensor]:
    """Weighted least squares with the constant fixed to -1: ``min Σ wᵢ (Dᵢθ - 1)²``.

    ``ridge`` adds ``ridge · trace / K`` to the normal matrix's diagonal: the differentiable mode uses a tiny one
    so that a degenerate cloud's solve, and so its backward, stays finite.

    Args:
        design: ``(B, N, P)``.
        weights: ``(B, L, N)`` non-negative.

    Returns:
        ``coefficients (B, L, P)`` and ``ok (B, L)``.
    """
    reduced = design[..., :-1].to(torch.float64)  # (B, N, K)
    weighted = weights.to(torch.float64).unsqueeze(-1) * reduced.unsqueeze(1)  # (B, L, N, K)
    normal = weighted.transpose(-1, -2) @ reduced.unsqueeze(1)  # (B, L, K, K)
    if ridge:
        size = normal.shape[-1]
        trace = normal.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-12)
        normal = normal + (ridge * trace / size).view(*trace.shape, 1, 1) * torch.eye(
            size, dtype=normal.dtype, device=normal.device
        )
    rhs = weighted.sum(-2, keepdim=True).transpose(-1, -2)  # (B, L, K, 1)
    solution, info = torch.linalg.solve_ex(normal, rhs)
    solution = solution.squeeze(-1)
    ok = (info == 0) & torch.isfinite(solution).all(-1)
    solution = torch.where(ok.unsqueeze(-1), solution, torch.zeros_like(solution))
    return torch.cat([solution, -torch.ones_like(solution[..., :1])], dim=-1), ok


def sampson_weights(design: Tensor, coefficients: Tensor, inliers: Tensor) -> Tensor:
    """``inlier / ‖∇f(x)‖²``: weights that make the algebraic refit approximate a geometric fit (the fitters use
    `refit_weights`, which fuses this with the residuals in one product; this stays as its reference)."""
    grad_sq = gradient_norm_quadric(coefficients.to(design.dtype)) @ design.transpose(1, 2)  # (B, L, N)
    weight = inliers.to(design.dtype)
    typical = (grad_sq * weight).sum(-1, keepdim=True) / weight.sum(-1, keepdim=True).clamp_min(1)
    return weight / torch.maximum(grad_sq, 1e-3 * typical.clamp_min(1e-12))


def cloud_spread(normalized: Tensor, mask: Tensor) -> Tensor:
    """Largest side ``(B,)`` of each normalised cloud's bounding box (valid points of ``mask (B, N)`` only; 0 for
    an empty cloud)."""
    mask = mask.unsqueeze(-1)
    high = torch.where(mask, normalized, torch.full_like(normalized, -torch.inf)).amax(1)
    low = torch.where(mask, normalized, torch.full_like(normalized, torch.inf)).amin(1)
    spread = (high - low).amax(-1)
    return torch.where(torch.isfinite(spread), spread, torch.zeros_like(spread))


def _points_of(design: Tensor) -> tuple[Tensor, int]:
    """The points back from their monomials ``[x², ..., xy, ..., x, ..., 1]`` (the linear columns)."""
    num_coeffs = design.shape[-1]
    dim = 3 if num_coeffs == 10 else 2
    return design[..., num_coeffs - 1 - dim : num_coeffs - 1], dim


def _sampson_sq_naive(coefficients: Tensor, points: Tensor, dim: int) -> Tensor:
    """f²/‖∇f‖² of one quadric at ``points (N, d)``, with ∇f from the symmetric matrix form."""
    matrix = coefficients_to_matrix(coefficients)
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)
    value = ((homogeneous @ matrix) * homogeneous).sum(1)
    gradient = 2 * homogeneous @ matrix[:, :dim]
    return value.square() / gradient.square().sum(1).clamp_min(torch.finfo(points.dtype).tiny)


def _ray_sq_naive(coefficients: Tensor, points: Tensor, origin: Tensor, grazing: float, lateral: float) -> Tensor:
    """`RayNoise`'s residual of one quadric at ``points (N, 3)`` as written: the unit ray ``u`` from ``origin``,
    ``cos θ = |∇f·u| / ‖∇f‖``, ``r² = f² (1 + λ²) / (‖∇f‖² ((cos θ + g (1 − cos θ))² + λ²))``."""
    matrix = coefficients_to_matrix(coefficients)
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)
    value = ((homogeneous @ matrix) * homogeneous).sum(1)
    gradient = 2 * homogeneous @ matrix[:, :3]
    ray = torch.nn.functional.normalize(points - origin, dim=1)
    grad_norm = gradient.norm(dim=1)
    cos = ((gradient * ray).sum(1).abs() / grad_norm).clamp_max(1.0)
    normal = cos + grazing * (1 - cos)
    return value.square() * (1 + lateral**2) / (grad_norm.square() * (normal.square() + lateral**2))


def squared_residuals_naive(design: Tensor, coefficients: Tensor, residual: str, ray: RayNoise | None = None) -> Tensor:
    """`squared_residuals` one hypothesis at a time, from the points and the quadric's matrix."""
    points, dim = _points_of(design)
    out = torch.empty(coefficients.shape[:2] + design.shape[1:2], dtype=design.dtype)
    for b in range(coefficients.shape[0]):
        for h in range(coefficients.shape[1]):
            theta = coefficients[b, h].to(design.dtype)
            if residual == "sampson" and ray is not None and bool(ray.use[b]):
                out[b, h] = _ray_sq_naive(theta, points[b], ray.origin[b].to(design.dtype), ray.grazing, ray.lateral)
            elif residual == "sampson":
                out[b, h] = _sampson_sq_naive(theta, points[b], dim)
            else:
                out[b, h] = (design[b] @ (theta / theta.norm())).square()
    return out


def score_hypotheses_naive(
    design: Tensor,
    coefficients: Tensor,
    threshold_sq: Tensor,
    residual: str,
    marginal: bool = False,
    ray: RayNoise | None = None,
) -> tuple[Tensor, Tensor]:
    """`score_hypotheses` as written in the thesis: count the inliers, break ties by their residual sum
    (``marginal``: Σ over the inliers of (1 − |r|/τ)²)."""
    residual_sq = squared_residuals_naive(design, coefficients, residual, ray)
    keys = torch.empty(coefficients.shape[:2], dtype=torch.float64)
    counts = torch.empty(coefficients.shape[:2], dtype=torch.long)
    num_points = design.shape[1]
    for b in range(coefficients.shape[0]):
        for h in range(coefficients.shape[1]):
            ratio = residual_sq[b, h] / threshold_sq[b]
            inliers = ratio < 1
            counts[b, h] = int(inliers.sum())
            keys[b, h] = float(inliers.sum()) - float(ratio[inliers].sum()) / num_points
            if marginal:
                keys[b, h] = float(((1 - ratio[inliers].sqrt()) ** 2).sum())
    return keys, counts


def axis_filter_naive(
    coefficients: Tensor,
    spread: Tensor,
    scale: Tensor,
    max_axis_ratio: float,
    max_axis_factor: float,
    min_semiaxis: float | None,
    max_semiaxis: float | None,
) -> Tensor:
    """`axis_filter` one hypothesis at a time: centre by a solve, semi-axes from an eigen-decomposition."""
    dim = dim_from_coefficients(coefficients)
    valid = torch.zeros(coefficients.shape[:2], dtype=torch.bool)
    for b in range(coefficients.shape[0]):
        for h in range(coefficients.shape[1]):
            theta = coefficients[b, h].double()
            matrix = coefficients_to_matrix(theta / theta.norm())
            if torch.trace(matrix[:dim, :dim]) < 0:
                matrix = -matrix
            shape = matrix[:dim, :dim]
            eigenvalues = torch.linalg.eigvalsh(shape)
            if eigenvalues[0] <= 1e-12 * eigenvalues[-1].abs().clamp_min(1e-300):
                continue
            center = -torch.linalg.solve(shape, matrix[:dim, dim])
            radius_sq = -(matrix[dim, dim] + matrix[:dim, dim] @ center)
            if radius_sq <= 0:
                continue
            semiaxes = (radius_sq / eigenvalues).sqrt()  # descending (eigenvalues ascending)
            largest, smallest = float(semiaxes[0]), float(semiaxes[-1])
            ok = largest <= max_axis_ratio * smallest and largest <= max_axis_factor * float(spread[b])
            ok = ok and (min_semiaxis is None or smallest * float(scale[b]) >= min_semiaxis)
            ok = ok and (max_semiaxis is None or largest * float(scale[b]) <= max_semiaxis)
            valid[b, h] = ok
    return valid


def extent_filter_naive(
    coefficients: Tensor, centroid: Tensor, scale: Tensor, window: Tensor, max_extent: float
) -> Tensor:
    """`extent_filter` one hypothesis at a time: centre by a solve, the silhouette's half-widths from the
    semi-axes and axes of an eigen-decomposition (``√Σₖ (aₖ Rᵢₖ)²``), in metres."""
    valid = torch.zeros(coefficients.shape[:2], dtype=torch.bool)
    for b in range(coefficients.shape[0]):
        if torch.isinf(window[b]).any():
            valid[b] = True
            continue
        for h in range(coefficients.shape[1]):
            matrix = coefficients_to_matrix(coefficients[b, h].double())
            if torch.trace(matrix[:3, :3]) < 0:
                matrix = -matrix
            eigenvalues, axes = torch.linalg.eigh(matrix[:3, :3])
            if eigenvalues[0] <= 0:
                continue
            center = -torch.linalg.solve(matrix[:3, :3], matrix[:3, 3])
            radius_sq = -(matrix[3, 3] + matrix[:3, 3] @ center)
            if radius_sq <= 0:
                continue
            semiaxes = float(scale[b]) * (radius_sq / eigenvalues).sqrt()
            metric = centroid[b].double() + float(scale[b]) * center
            if metric[2] <= MIN_DEPTH:
                continue
            half = ((axes * semiaxes).square().sum(-1)).sqrt()  # (3,): the silhouette's half-extent per axis
            widths = 2 * half[:2] / metric[2]
            valid[b, h] = bool((widths <= max_extent * window[b]).all())
    return valid


def weighted_refit_naive(design: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """`weighted_refit` (no ridge) as one weighted least-squares problem per candidate (`torch.linalg.lstsq`)."""
    reduced = design[..., :-1].double()
    out = torch.zeros(weights.shape[:2] + design.shape[-1:], dtype=torch.float64)
    ok = torch.zeros(weights.shape[:2], dtype=torch.bool)
    for b in range(weights.shape[0]):
        for candidate in range(weights.shape[1]):
            root = weights[b, candidate].double().clamp_min(0).sqrt().unsqueeze(-1)
            solution = torch.linalg.lstsq(root * reduced[b], root[:, 0], driver="gelsd").solution
            if torch.isfinite(solution).all():
                out[b, candidate] = torch.cat([solution, solution.new_tensor([-1.0])])
                ok[b, candidate] = True
    return out, ok


def _value_and_gradient(points: Tensor, design: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:
    """``f`` ``(B, N)`` and ``∇f = 2Ax + b`` ``(B, N, 3)`` of quadrics ``theta (B, P)`` at the points."""
    matrix = coefficients_to_matrix(theta)  # (B, 4, 4)
    value = (design @ theta.unsqueeze(-1)).squeeze(-1)
    return value, 2 * (points @ matrix[:, :3, :3] + matrix[:, :3, 3].unsqueeze(1))  # A symmetric


def _sampson_residual(points: Tensor, design: Tensor, theta: Tensor) -> Tensor:
    """`_sampson_jacobian`'s residuals alone ``(B, N)``."""
    value, gradient = _value_and_gradient(points, design, theta)
    return value / gradient.square().sum(-1).clamp_min(torch.finfo(value.dtype).tiny).sqrt()


def _sampson_jacobian(points: Tensor, design: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:
    """Sampson residuals ``r = f / ‖∇f‖`` ``(B, N)`` of quadrics ``theta (B, P)`` and their Jacobian ``(B, N, P)``.

    ``∇f(x) = 2Ax + b`` is linear in θ, so ``∂‖∇f‖²/∂θ = 2 q`` with ``q = Jₓᵀ ∇f`` (per point: 2x·∇fₓ, 2y·∇f_y,
    2z·∇f_z, y∇fₓ + x∇f_y, z∇fₓ + x∇f_z, z∇f_y + y∇f_z, ∇f, 0), and ``∂r/∂θ = (m − (f/‖∇f‖²) q) / ‖∇f‖``."""
    value, gradient = _value_and_gradient(points, design, theta)
    outer = points.unsqueeze(-1) * gradient.unsqueeze(-2)  # (B, N, 3, 3): x_j ∇f_k
    flat = outer.flatten(-2)
    cross = flat[..., [1, 2, 5]] + flat[..., [3, 6, 7]]  # xy, xz, yz pairs: x∇f_y + y∇fₓ, ...
    q = torch.cat([2 * outer.diagonal(dim1=-2, dim2=-1), cross, gradient, torch.zeros_like(value).unsqueeze(-1)], -1)
    grad_sq = gradient.square().sum(-1).clamp_min(torch.finfo(value.dtype).tiny)  # (B, N)
    norm = grad_sq.sqrt()
    residual = value / norm
    jacobian = (design - (value / grad_sq).unsqueeze(-1) * q) / norm.unsqueeze(-1)
    return residual, jacobian


def _geman_mcclure_weights(residual: Tensor, mask: Tensor, c_sq: Tensor) -> Tensor:
    """The IRLS weights ``c⁴ / (r² + c²)²`` of the Geman–McClure loss ``Σ r²/(r² + c²)`` at the residuals ``(B, N)``,
    0 off ``mask`` (float, ``(B, N)``); ``c_sq (B, 1)``."""
    return mask * c_sq.square() / (residual.square() + c_sq).square()


def geometric_refine(
    points: Tensor, design: Tensor, coefficients: Tensor, use: Tensor, scale_sq: Tensor, iterations: int = 6
) -> tuple[Tensor, Tensor]:
    """Minimise a robust loss of the Sampson distance itself, ``Σ r²/(r² + c²)`` (Geman–McClure) over the points in
    ``use``, by Levenberg–Marquardt from ``coefficients``, with the constant coefficient held at −1.

    The local optimisation's reweighted algebraic refits converge to a point that is not the Sampson minimiser:
    each round holds its weights fixed, and on a partial, noisy view that fixed point is a shrunken ellipsoid (the
    algebraic fit's bias on short arcs). This minimises the distance itself, one cloud per row, a fixed number of
    damped Gauss–Newton steps on the iteratively reweighted problem, each kept only where it lowers the loss.

    Args:
        points: ``(B, N, 3)`` normalised points; design: their monomials ``(B, N, P)``.
        coefficients: ``(B, P)`` the start (any scale; constant ≠ 0). use: ``(B, N)`` bool, the points that count.
        scale_sq: ``(B,)`` c², the loss's scale in normalised units.

    Returns:
        ``coefficients (B, P)`` (constant −1) and ``ok (B,)``: False where the start had no usable constant or
        too few points; those rows keep their start, scaled.
    """
    dtype = torch.float64
    points, design, use = points.to(dtype), design.to(dtype), use
    constant = coefficients[:, -1:].to(dtype)
    usable = (constant.abs() > torch.finfo(dtype).eps).squeeze(-1) & (use.sum(-1) >= design.shape[-1])
    start = coefficients.to(dtype)
    theta = torch.where(usable.unsqueeze(-1), -start / constant.where(usable.unsqueeze(-1), 1.0), start)
    c_sq = scale_sq.to(dtype).clamp_min(torch.finfo(dtype).tiny).unsqueeze(-1)  # (B, 1)
    weight_mask = use.to(dtype)

    def loss(residual: Tensor) -> Tensor:
        r_sq = residual.square()
        return (weight_mask * r_sq / (r_sq + c_sq)).nan_to_num(torch.inf).sum(-1)

    residual, jacobian = _sampson_jacobian(points, design, theta)
    current = loss(residual)
    damping = torch.full_like(current, 1e-3)
    free = design.shape[-1] - 1
    eye = torch.eye(free, dtype=dtype, device=design.device)
    for _ in range(iterations):
        weights = _geman_mcclure_weights(residual, weight_mask, c_sq)  # (B, N)
        jac = jacobian[..., :free]  # the constant stays at −1
        weighted = jac * weights.unsqueeze(-1)
        normal = weighted.transpose(1, 2) @ jac  # (B, 9, 9)
        rhs = (weighted * residual.unsqueeze(-1)).sum(1)  # (B, 9)
        level = normal.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(torch.finfo(dtype).tiny)
        step, info = torch.linalg.solve_ex(normal + (damping * level).view(-1, 1, 1) * eye, -rhs.unsqueeze(-1))
        step = torch.cat([step.squeeze(-1), torch.zeros_like(step[:, :1, 0])], -1)
        trial = theta + step
        trial_residual = _sampson_residual(points, design, trial)
        trial_loss = loss(trial_residual)
        better = usable & (info == 0) & torch.isfinite(trial_loss) & (trial_loss < current)
        if not bool(better.any()):  # no cloud moved: damp harder, or stop once every step is negligible
            damping = damping * 4
            if bool((step.abs().amax(-1) <= 1e-12 * theta.abs().amax(-1)).all()):
                break
            continue
        theta = torch.where(better.unsqueeze(-1), trial, theta)
        current = torch.where(better, trial_loss, current)
        damping = torch.where(better, damping / 3, damping * 4)
        residual, jacobian = _sampson_jacobian(points, design, theta)
    return theta, usable


def roundness_shrink(
    points: Tensor, design: Tensor, theta: Tensor, use: Tensor, view: Tensor, prior: float, noise: float
) -> tuple[Tensor, Tensor]:
    """The round-fruit prior on the depth a partial view cannot see: how much to scale each fit along its line of
    sight, ``log s (B,)``, and ``ok (B,)`` (False where the fit or its covariance is unusable: ``log s`` 0 there).

    A camera sees a fruit's near side: its silhouette pins the axes across the view, but the depth through the
    centre rests on the curvature of a noisy cap. The fit's shape along the view is
    ``g = log(chord / √(silhouette area / π))`` (the half-chord through the centre along the view over the
    silhouette's mean radius; 0 for a sphere), ``g = ¼ log det A − ¾ log vᵀAv`` for the quadratic part A and the
    unit view direction v. Fruit are near-round: ``g ~ N(0, prior²)`` among fruit. The fit measures g with the
    variance ``noise² · ∇gᵀ Σ ∇g``, Σ the Gauss–Newton covariance of the coefficients (Geman–McClure weights at
    c = 2σ̂ of the Sampson residuals, residual variance from the weighted residuals), ``noise`` the factor by which
    that covariance understates the error on a camera's crops (error along the rays that the fit absorbs and no
    residual shows, a fruit that is no exact ellipsoid). The posterior mean of g is ``w·g`` with
    ``w = prior² / (prior² + noise²·var)``: ``log s = −(1 − w)·g``. A precise fit keeps its depth (w → 1), a far,
    noisy one moves towards the silhouette's sphere.

    Args:
        points: ``(B, N, 3)`` normalised points; design: their monomials ``(B, N, 10)``; theta: ``(B, 10)`` the
            fits in that frame (any scale with constant ≠ 0); use: ``(B, N)`` bool, the fit's inliers.
        view: ``(B, 3)`` unit line of sight to each fit's centre (the camera at the origin of the crop's frame).
        prior: the spread of g among fruit (log units). noise: the covariance's correction factor.
    """
    dtype = torch.float64
    points, design, view = points.to(dtype), design.to(dtype), view.to(dtype)
    constant = theta[:, -1:].to(dtype)
    usable = (constant.abs() > torch.finfo(dtype).eps).squeeze(-1) & (use.sum(-1) > design.shape[-1])
    theta = -theta.to(dtype) / constant.where(usable.unsqueeze(-1), 1.0)
    residual, jacobian = _sampson_jacobian(points, design, theta)
    absolute = torch.where(use, residual.abs(), torch.nan)
    c_sq = (2 * 1.4826 * absolute.nanmedian(-1).values.nan_to_num(0.0)).square().clamp_min(torch.finfo(dtype).tiny)
    weights = _geman_mcclure_weights(residual, use.to(dtype), c_sq.unsqueeze(-1))
    free = design.shape[-1] - 1
    jac = jacobian[..., :free]
    normal = (jac * weights.unsqueeze(-1)).transpose(1, 2) @ jac  # (B, 9, 9)
    dof = (weights.sum(-1) - free).clamp_min(1.0)
    variance = (weights * residual.square()).sum(-1) / dof
    quadratic = coefficients_to_matrix(theta)[:, :3, :3]
    along = (view.unsqueeze(1) @ quadratic @ view.unsqueeze(-1)).view(-1)  # vᵀAv
    sign, logdet = torch.linalg.slogdet(quadratic)
    usable = usable & (sign > 0) & (along > 0)
    safe = torch.where(usable.view(-1, 1, 1), quadratic, torch.eye(3, dtype=dtype, device=points.device))
    along = torch.where(usable, along, 1.0)
    g = 0.25 * logdet.where(usable, 0.0) - 0.75 * along.log()
    inverse, _ = torch.linalg.inv_ex(safe)
    slope = 0.25 * inverse - 0.75 * view.unsqueeze(-1) * view.unsqueeze(-2) / along.view(-1, 1, 1)  # ∂g/∂A
    gradient = torch.cat(
        [slope.diagonal(dim1=-2, dim2=-1), slope[:, [0, 0, 1], [1, 2, 2]], torch.zeros_like(slope[:, 0, :])], -1
    )  # ∂g/∂θ over the 9 free coefficients: a11 a22 a33, then xy xz yz (A_ij = θ/2, twice), linear terms 0
    solution, info = torch.linalg.solve_ex(normal, gradient.unsqueeze(-1))
    spread_sq = noise**2 * variance * (gradient.unsqueeze(1) @ solution).view(-1)
    usable = usable & (info == 0) & torch.isfinite(spread_sq) & (spread_sq >= 0)
    weight = prior**2 / (prior**2 + spread_sq.where(usable, 0.0))
    return torch.where(usable, -(1 - weight) * g, 0.0), usable


def scale_along(theta: Tensor, view: Tensor, log_scale: Tensor) -> Tensor:
    """Quadrics ``theta (B, 10)`` stretched by ``exp(log_scale) (B,)`` along ``view (B, 3)`` (unit) about the point
    where the line of sight through each centre enters it (the near surface stays where the camera saw it; the
    silhouette is unchanged and the volume scales by the factor). Ellipsoids in (any scale), unit-norm quadrics out."""
    dtype = theta.dtype
    matrix = coefficients_to_matrix(theta)
    quadratic, half = matrix[:, :3, :3], matrix[:, :3, 3]
    center = -torch.linalg.solve(quadratic, half.unsqueeze(-1)).squeeze(-1)
    depth_sq = -(matrix[:, 3, 3] + (half * center).sum(-1))  # −f(centre)
    along = (view.unsqueeze(1) @ quadratic @ view.unsqueeze(-1)).view(-1)
    chord = (depth_sq / along).clamp_min(0).sqrt()
    pivot = center - chord.unsqueeze(-1) * view
    outer = view.unsqueeze(-1) * view.unsqueeze(-2)
    eye = torch.eye(3, dtype=dtype, device=theta.device)
    inverse = eye + (torch.exp(-log_scale).view(-1, 1, 1) - 1) * outer  # S⁻¹
    back = torch.zeros_like(matrix)  # H⁻¹: x = p + S⁻¹(x' − p)
    back[:, :3, :3] = inverse
    back[:, :3, 3] = ((eye - inverse) @ pivot.unsqueeze(-1)).squeeze(-1)
    back[:, 3, 3] = 1.0
    out = matrix_to_coefficients(back.transpose(1, 2) @ matrix @ back)
    return out / out.norm(dim=-1, keepdim=True)

"""Hypothesis operations of the differentiable fitter: the semi-axis filter, residuals, inliers and refits.

All batched over clouds B, hypotheses H (or a few candidates L) and points N, in the normalised frame of
`models.ellipsoid.prepare_points`, and differentiable where the soft fitter needs them to be. The hard fitter's
own operations are numpy (`models.fitter`); the tests hold both to the same one-hypothesis-at-a-time references
(`tests/models/fitter/naive.py`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from greenhouse_vision.models.ops.quadric import (
    dim_from_coefficients,
    eigenvalue_range_from_invariants,
    ellipsoid_from_invariants,
    gradient_norm_quadric,
    monomials,
    shape_invariants,
)

__all__ = ["axis_filter", "cloud_spread", "far_design", "inlier_mask", "squared_residuals", "weighted_refit"]


def axis_filter(
    coefficients: Tensor,
    spread: Tensor,
    scale: Tensor,
    max_axis_ratio: float,
    max_axis_factor: float,
    min_semiaxis: float | None,
    max_semiaxis: float | None,
) -> Tensor:
    """Real ellipsoids whose semi-axes pass the thesis's filters (closed forms: no LU or eigensolver; float64).

    Args:
        coefficients: ``(B, H, P)`` in the normalised frame.
        spread: ``(B,)`` largest bounding-box side of the normalised cloud.
        scale: ``(B,)`` metres per normalised unit, for the optional metric size bounds.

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


def squared_residuals(design: Tensor, coefficients: Tensor, residual: str, min_gradient_sq: float = 0.0) -> Tensor:
    """Squared residuals of all points to all hypotheses from one matrix product.

    Args:
        design: ``(B, N, P)`` monomials of the (normalised) points.
        coefficients: ``(B, H, P)``.
        residual: ``"sampson"`` (``f²/‖∇f‖²``) or ``"algebraic"`` (``f²`` for unit-norm coefficients).
        min_gradient_sq: floor of ``‖∇f‖²`` (the differentiable mode needs one well above 0 for finite gradients).

    Returns:
        ``(B, H, N)``.
    """
    num_hypotheses = coefficients.shape[1]
    if residual == "sampson":
        stacked = torch.cat([coefficients, gradient_norm_quadric(coefficients)], dim=1)  # (B, 2H, P)
        values = stacked @ design.transpose(1, 2)  # (B, 2H, N)
        value, grad_sq = values[:, :num_hypotheses], values[:, num_hypotheses:]
        return value.square() / grad_sq.clamp_min(max(min_gradient_sq, torch.finfo(values.dtype).tiny))
    unit = coefficients / coefficients.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(coefficients.dtype).tiny)
    return (unit @ design.transpose(1, 2)).square()  # (B, H, N)


def inlier_mask(design: Tensor, coefficients: Tensor, threshold_sq: Tensor, residual: str) -> Tensor:
    """``(B, H, N)`` bool: residual below the threshold (padding, placed far away, never is)."""
    residual_sq = squared_residuals(design, coefficients.to(design.dtype), residual)
    return residual_sq < threshold_sq.view(-1, 1, 1).to(design.dtype)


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


def cloud_spread(normalized: Tensor, mask: Tensor) -> Tensor:
    """Largest side ``(B,)`` of each normalised cloud's bounding box (valid points of ``mask (B, N)`` only; 0 for
    an empty cloud)."""
    mask = mask.unsqueeze(-1)
    high = torch.where(mask, normalized, torch.full_like(normalized, -torch.inf)).amax(1)
    low = torch.where(mask, normalized, torch.full_like(normalized, torch.inf)).amin(1)
    spread = (high - low).amax(-1)
    return torch.where(torch.isfinite(spread), spread, torch.zeros_like(spread))

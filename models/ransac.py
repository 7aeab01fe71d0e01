"""Batched RANSAC for ellipsoids (9-point samples) and ellipses (5-point samples).

The classical method of the reference thesis, vectorised: every cloud of a padded batch draws H minimal samples,
solves all of them as one batched linear solve, keeps the real ellipsoids (invariant test) that pass the
semi-axis filters, and scores all surviving hypotheses against all points as one matrix product per chunk.
Local optimisation (LO-RANSAC) refits the best few hypotheses on their inliers.

`SoftRansacEllipsoid` (``soft_ransac``) is the differentiable mode built from the same blocks: soft inlier
scores, softmax hypothesis weights, the expected volume and its spread, optional per-point weights and
sampling logits, and a soft-weighted refit of the top hypotheses.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor, nn

from greenhouse_vision.models.ellipsoid import EllipsoidFit, PreparedPoints, fit_from_normalized, prepare_points
from greenhouse_vision.models.ops import (
    coefficients_to_matrix,
    dim_from_coefficients,
    ellipsoid_iou,
    gradient_norm_quadric,
    is_ellipsoid,
    monomials,
    num_coefficients,
    quadric_volume,
    sample_subsets,
    shape_eigenvalue_range,
    shape_invariants,
)
from greenhouse_vision.models.registry import register_model

__all__ = [
    "RansacEllipsoid",
    "RansacEllipse",
    "SoftRansacEllipsoid",
    "SoftFit",
    "soft_inlier_scores",
    "ransac_naive",
    "search_threshold",
    "RESIDUALS",
    "SAMPLINGS",
]

RESIDUALS = ("algebraic", "sampson")


def _check_positive(name: str, value, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def solve_minimal(rows: Tensor) -> tuple[Tensor, Tensor]:
    """Quadrics through minimal samples, with the constant coefficient fixed to -1.

    The clouds are centred on their centroid, so a fitted ellipsoid never passes through the origin and
    the constant term is never 0: fixing it turns the null-space problem into a K×K solve.

    Args:
        rows: ``(..., K, P)`` monomials of the sample points, K = P - 1.

    Returns:
        ``coefficients (..., P)`` and ``ok (...,)``, False for singular samples (dropped by the caller).
    """
    matrix = rows[..., :-1]  # (..., K, K)
    rhs = torch.ones(rows.shape[:-1] + (1,), dtype=rows.dtype, device=rows.device)
    solution, info = torch.linalg.solve_ex(matrix, rhs)
    solution = solution.squeeze(-1)
    ok = (info == 0) & torch.isfinite(solution).all(-1)
    solution = torch.where(ok.unsqueeze(-1), solution, torch.zeros_like(solution))
    return torch.cat([solution, -torch.ones_like(solution[..., :1])], dim=-1), ok


class _MinimalSolve(torch.autograd.Function):
    """`solve_minimal`'s ``A x = 1`` with one LU factorisation shared by forward and backward.

    Singular samples get x = 0, ``ok = False`` and a zero gradient (instead of the NaN a singular solve's
    backward spreads into every other gradient of the batch).
    """

    @staticmethod
    def forward(ctx, matrix):
        lu, pivots, info = torch.linalg.lu_factor_ex(matrix)
        ones = torch.ones(matrix.shape[:-1] + (1,), dtype=matrix.dtype, device=matrix.device)
        solution = torch.linalg.lu_solve(lu, pivots, ones)
        ok = (info == 0) & torch.isfinite(solution).all(-1).all(-1)
        solution = torch.where(ok.view(*ok.shape, 1, 1), solution, torch.zeros_like(solution))
        ctx.save_for_backward(lu, pivots, solution, ok)
        ctx.mark_non_differentiable(ok)
        return solution.squeeze(-1), ok

    @staticmethod
    def backward(ctx, grad_solution, grad_ok):
        lu, pivots, solution, ok = ctx.saved_tensors
        adjoint = torch.linalg.lu_solve(lu, pivots, grad_solution.unsqueeze(-1), adjoint=True)  # A⁻ᵀ g
        adjoint = torch.where(ok.view(*ok.shape, 1, 1), adjoint, torch.zeros_like(adjoint))
        return -(adjoint @ solution.transpose(-1, -2))  # ∂L/∂A = −A⁻ᵀ g xᵀ


def solve_minimal_differentiable(rows: Tensor) -> tuple[Tensor, Tensor]:
    """`solve_minimal` with gradients to the rows (zero for singular samples), one factorisation."""
    solution, ok = _MinimalSolve.apply(rows[..., :-1])
    return torch.cat([solution, -torch.ones_like(solution[..., :1])], dim=-1), ok


def axis_filter(
    coefficients: Tensor,
    spread: Tensor,
    scale: Tensor,
    max_axis_ratio: float,
    max_axis_factor: float,
    min_semiaxis: float | None,
    max_semiaxis: float | None,
) -> Tensor:
    """Real ellipsoids whose semi-axes pass the thesis's filters (closed forms: no LU or eigensolver).

    Args:
        coefficients: ``(B, H, P)`` in the normalised frame.
        spread: ``(B,)`` largest bounding-box side of the normalised cloud.
        scale: ``(B,)`` metres per normalised unit, for the optional metric size bounds.

    Returns:
        ``(B, H)`` bool.
    """
    dim = dim_from_coefficients(coefficients)
    valid = is_ellipsoid(coefficients)
    oriented = torch.where(coefficients[..., :dim].sum(-1, keepdim=True) < 0, -coefficients, coefficients)
    _, _, det_shape, det_form, _ = shape_invariants(oriented)
    radius_sq = -det_form / torch.where(valid, det_shape, torch.ones_like(det_shape))  # -f(centre)
    low, high = shape_eigenvalue_range(oriented)
    largest = (radius_sq / low).clamp_min(0).sqrt()
    smallest = (radius_sq / high).clamp_min(0).sqrt()
    valid = valid & (largest <= max_axis_ratio * smallest) & (largest <= max_axis_factor * spread.unsqueeze(-1))
    if min_semiaxis is not None:
        valid = valid & (smallest * scale.unsqueeze(-1) >= min_semiaxis)
    if max_semiaxis is not None:
        valid = valid & (largest * scale.unsqueeze(-1) <= max_semiaxis)
    return valid & torch.isfinite(largest)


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


def score_hypotheses(
    design: Tensor, coefficients: Tensor, threshold_sq: Tensor, residual: str, buffer: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Inlier count of every hypothesis and the score that breaks its ties by residual sum.

    One batched matrix product gives ``f`` and ``τ²‖∇f‖²`` for all hypotheses and points; the rest are in-place
    passes over that product (allocation, not arithmetic, dominates on CPU): ``s = min(r²/τ², 1)``, then
    ``Σs`` and ``Σ⌊s⌋`` (the outliers). Padded points must sit far away (see `_far_design`), so no mask is needed.

    Args:
        design: ``(B, N, P)`` monomials of the normalised points, padding replaced by far points.
        coefficients: ``(B, H, P)``.
        threshold_sq: ``(B,)`` squared threshold in normalised units.
        buffer: optional flat scratch tensor with at least ``B·2H·N`` elements, reused across calls.

    Returns:
        ``key (B, H)`` float64 = count − Σ_inliers (r²/τ²) / N, so ordering by key is ordering by count, then
        by the smaller residual sum; ``count (B, H)``.
    """
    batch, num_points, _ = design.shape
    num_hypotheses = coefficients.shape[1]
    coefficients = coefficients.to(design.dtype)
    tiny = torch.finfo(design.dtype).tiny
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
    total = scaled.sum(-1).double()
    outliers = scaled.floor_().sum(-1).double()
    count = num_points - outliers
    key = count - (total - outliers) / num_points
    return key, count.long()


def inlier_mask(design: Tensor, coefficients: Tensor, threshold_sq: Tensor, residual: str) -> Tensor:
    """``(B, H, N)`` bool: residual below the threshold (padding, placed far away, never is)."""
    residual_sq = squared_residuals(design, coefficients.to(design.dtype), residual)
    return residual_sq < threshold_sq.view(-1, 1, 1).to(design.dtype)


def _far_design(prepared: PreparedPoints) -> Tensor:
    """Monomials of the normalised points with padding and dropped points moved 1000 units away.

    For any hypothesis that passes the axis filters (ratio ≤ max_axis_ratio, size ≤ a few units) such a point has
    a Sampson and algebraic residual in the hundreds, so it is never an inlier and scoring needs no mask.
    """
    far = torch.full_like(prepared.normalized, 1e3)
    return monomials(torch.where(prepared.mask.unsqueeze(-1), prepared.normalized, far))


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


def _sampson_weights(design: Tensor, coefficients: Tensor, inliers: Tensor) -> Tensor:
    """``inlier / ‖∇f(x)‖²``: weights that make the algebraic refit approximate a geometric fit."""
    grad_sq = gradient_norm_quadric(coefficients.to(design.dtype)) @ design.transpose(1, 2)  # (B, L, N)
    weight = inliers.to(design.dtype)
    typical = (grad_sq * weight).sum(-1, keepdim=True) / weight.sum(-1, keepdim=True).clamp_min(1)
    return weight / torch.maximum(grad_sq, 1e-3 * typical.clamp_min(1e-12))


def _spread(prepared: PreparedPoints) -> Tensor:
    """Largest side of each normalised cloud's bounding box, ``(B,)``."""
    mask = prepared.mask.unsqueeze(-1)
    high = torch.where(mask, prepared.normalized, torch.full_like(prepared.normalized, -torch.inf)).amax(1)
    low = torch.where(mask, prepared.normalized, torch.full_like(prepared.normalized, torch.inf)).amin(1)
    spread = (high - low).amax(-1)
    return torch.where(torch.isfinite(spread), spread, torch.zeros_like(spread))


class RansacEllipsoid(nn.Module):
    """Batched RANSAC ellipsoid fitter (LO-RANSAC with adaptive stopping, memory-bounded chunks).

    Args:
        num_hypotheses: maximum number of minimal samples per cloud (the thesis's "iterations").
        threshold: inlier threshold in metres (Sampson distance) or, for ``residual="algebraic"``, on the
            algebraic distance of unit-norm coefficients in the normalised frame, scaled back to metres.
        residual: ``"sampson"`` (default) or ``"algebraic"``.
        max_axis_ratio: largest / smallest semi-axis allowed (thesis: 2).
        max_axis_factor: largest semi-axis ≤ factor × the cloud's largest bounding-box side (thesis: 5).
        min_semiaxis, max_semiaxis: optional metric bounds on the semi-axes, metres.
        confidence: adaptive stopping probability P in ``m = ln(1-P)/ln(1-w^K)``; None draws all hypotheses.
        local_optimization: refit the best ``lo_candidates`` hypotheses on their inliers ``lo_iterations`` times.
        refit: a final Sampson-weighted least-squares refit on the winner's inliers, kept if it scores no worse.
        chunk_elements: hypotheses × points evaluated at once, bounding memory (≈ 12 bytes each).
        dim: 3 for ellipsoids, 2 for ellipses.
    """

    def __init__(
        self,
        num_hypotheses: int = 1000,
        threshold: float = 0.002,
        residual: str = "sampson",
        max_axis_ratio: float = 2.0,
        max_axis_factor: float = 5.0,
        min_semiaxis: float | None = None,
        max_semiaxis: float | None = None,
        confidence: float | None = 0.999,
        local_optimization: bool = True,
        lo_candidates: int = 4,
        lo_iterations: int = 3,
        refit: bool = True,
        chunk_elements: int = 1 << 23,
        dim: int = 3,
    ):
        super().__init__()
        if not isinstance(num_hypotheses, int) or num_hypotheses < 1:
            raise ValueError(f"num_hypotheses must be a positive integer, got {num_hypotheses!r}")
        _check_positive("threshold", threshold)
        if residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {list(RESIDUALS)}, got {residual!r}")
        _check_positive("max_axis_ratio", max_axis_ratio)
        _check_positive("max_axis_factor", max_axis_factor)
        _check_positive("min_semiaxis", min_semiaxis, allow_none=True)
        _check_positive("max_semiaxis", max_semiaxis, allow_none=True)
        if confidence is not None and not 0 < confidence < 1:
            raise ValueError(f"confidence must be in (0, 1) or None, got {confidence!r}")
        if not isinstance(lo_candidates, int) or lo_candidates < 1:
            raise ValueError(f"lo_candidates must be a positive integer, got {lo_candidates!r}")
        if not isinstance(chunk_elements, int) or chunk_elements < 1:
            raise ValueError(f"chunk_elements must be a positive integer, got {chunk_elements!r}")
        self.dim = dim
        self.sample_size = num_coefficients(dim) - 1
        self.num_hypotheses = num_hypotheses
        self.threshold = float(threshold)
        self.residual = residual
        self.max_axis_ratio = float(max_axis_ratio)
        self.max_axis_factor = float(max_axis_factor)
        self.min_semiaxis = min_semiaxis
        self.max_semiaxis = max_semiaxis
        self.confidence = confidence
        self.local_optimization = local_optimization
        self.lo_candidates = lo_candidates
        self.lo_iterations = lo_iterations
        self.refit = refit
        self.chunk_elements = chunk_elements

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, num_hypotheses={self.num_hypotheses}, threshold={self.threshold}, "
            f"residual={self.residual!r}, confidence={self.confidence}, lo={self.local_optimization}"
        )

    def _filter(self, coefficients: Tensor, spread: Tensor, prepared: PreparedPoints) -> Tensor:
        return axis_filter(
            coefficients,
            spread,
            prepared.scale,
            self.max_axis_ratio,
            self.max_axis_factor,
            self.min_semiaxis,
            self.max_semiaxis,
        )

    @torch.no_grad()
    def forward(self, points: Tensor, mask: Tensor | None = None, generator: torch.Generator | None = None):
        """Fit one ellipsoid per cloud.

        Args:
            points: ``(B, N, d)`` metres; NaN/inf points are dropped and counted.
            mask: ``(B, N)`` bool, True for real points (padding is False).
            generator: seeded torch.Generator on the points' device; same seed, same fit.

        Returns:
            `EllipsoidFit`; clouds with fewer than K valid points or no valid hypothesis have ``found=False``.
        """
        prepared = prepare_points(points, mask, self.dim, self.sample_size)
        design = _far_design(prepared)  # (B, N, P)
        batch, num_points, num_coeffs = design.shape
        threshold_sq = (self.threshold / prepared.scale).square().to(design.dtype)  # (B,)
        spread = _spread(prepared)
        subsets = sample_subsets(prepared.mask, self.num_hypotheses, self.sample_size, generator)  # (B, H, K)

        best_key = design.new_full((batch, self.lo_candidates), -torch.inf, dtype=torch.float64)
        best_coeffs = design.new_zeros((batch, self.lo_candidates, num_coeffs))
        num_valid = torch.zeros(batch, dtype=torch.long, device=design.device)
        chunk = max(1, min(self.num_hypotheses, self.chunk_elements // max(1, batch * num_points)))
        # One scratch buffer for every chunk's (B, 2·Hc, N) product: fresh allocations cost more than the math.
        buffer = design.new_empty(batch * 2 * chunk * num_points)
        drawn = 0
        while drawn < self.num_hypotheses:
            index = subsets[:, drawn : drawn + chunk]  # (B, Hc, K)
            drawn += index.shape[1]
            rows = design.gather(1, index.reshape(batch, -1, 1).expand(-1, -1, num_coeffs))
            coeffs, ok = solve_minimal(rows.view(batch, index.shape[1], self.sample_size, num_coeffs))
            valid = ok & self._filter(coeffs, spread, prepared) & prepared.enough.unsqueeze(-1)  # (B, Hc)
            num_valid += valid.sum(1)
            width = int(valid.sum(1).max())
            if width:
                # Score only the surviving hypotheses: gather the valid ones of every cloud to the front.
                order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :width]
                coeffs = coeffs.gather(1, order.unsqueeze(-1).expand(-1, -1, num_coeffs))
                key, _ = score_hypotheses(design, coeffs, threshold_sq, self.residual, buffer)
                key = torch.where(valid.gather(1, order), key, torch.full_like(key, -torch.inf))
                best_key, best_coeffs = _merge_top(best_key, best_coeffs, key, coeffs, self.lo_candidates)
            if self.confidence is not None and drawn < self.num_hypotheses:
                if drawn >= self._required(best_key[:, 0], prepared.num_valid):
                    break
        del buffer

        key, coeffs = best_key, best_coeffs.double()
        if self.local_optimization:
            key, coeffs = self._optimize(design, prepared, spread, threshold_sq, key, coeffs, self.lo_iterations)
        top = key.argmax(1)
        key = key.gather(1, top.view(-1, 1))
        coeffs = coeffs.gather(1, top.view(-1, 1, 1).expand(-1, 1, num_coeffs))  # (B, 1, P)
        if self.refit:
            key, coeffs = self._optimize(design, prepared, spread, threshold_sq, key, coeffs, 1)
        inliers = inlier_mask(design, coeffs, threshold_sq, self.residual)[:, 0] & prepared.mask
        found = torch.isfinite(key[:, 0]) & prepared.enough & (inliers.sum(-1) >= self.sample_size)
        num_drawn = torch.full((batch,), drawn, dtype=torch.long, device=design.device)
        return fit_from_normalized(coeffs[:, 0].to(design.dtype), prepared, inliers, found, num_drawn, num_valid)

    def _required(self, best_key: Tensor, num_points: Tensor) -> float:
        """Hypotheses needed for ``confidence`` given the best inlier ratio so far (max over the batch)."""
        ratio = (best_key.ceil().clamp_min(0) / num_points.clamp_min(1)).clamp(0, 1)
        clean = ratio.double() ** self.sample_size
        required = math.log(1 - self.confidence) / torch.log1p(-clean.clamp(max=1 - 1e-12))
        required = torch.where(clean > 0, required, torch.full_like(required, math.inf))
        return float(required.max())

    def _optimize(self, design, prepared, spread, threshold_sq, key, coeffs, iterations):
        """LO step: Sampson-weighted refits on each candidate's inliers, kept where the score improves."""
        for _ in range(iterations):
            inliers = inlier_mask(design, coeffs, threshold_sq, self.residual)
            refit, ok = weighted_refit(design, _sampson_weights(design, coeffs, inliers))
            ok = ok & self._filter(refit, spread, prepared) & torch.isfinite(key)
            new_key, _ = score_hypotheses(design, refit, threshold_sq, self.residual)
            better = ok & (new_key >= key)
            key = torch.where(better, new_key, key)
            coeffs = torch.where(better.unsqueeze(-1), refit, coeffs)
        return key, coeffs


def _merge_top(best_key, best_coeffs, key, coeffs, keep):
    """Keep the ``keep`` highest-scoring hypotheses of the running set and a new chunk."""
    all_key = torch.cat([best_key, key], dim=1)
    all_coeffs = torch.cat([best_coeffs, coeffs.to(best_coeffs.dtype)], dim=1)
    top_key, top_index = all_key.topk(min(keep, all_key.shape[1]), dim=1)
    return top_key, all_coeffs.gather(1, top_index.unsqueeze(-1).expand(-1, -1, all_coeffs.shape[-1]))


class RansacEllipse(RansacEllipsoid):
    """The same fitter for 2D ellipses: 5-point samples, conic invariants, 2D filters."""

    def __init__(self, **kwargs):
        kwargs.setdefault("dim", 2)
        super().__init__(**kwargs)


SAMPLINGS = ("uniform", "gumbel", "reinforce")


def soft_inlier_scores(distance: Tensor, threshold: Tensor, beta: Tensor, weights: Tensor) -> Tensor:
    """Soft inlier count ``Σᵢ wᵢ·σ(β(τ − dᵢ))`` per hypothesis.

    Args:
        distance: ``(B, H, N)`` point-to-quadric distances (Sampson), normalised units.
        threshold: ``(B,)`` τ in the same units. beta: ``(B,)`` sharpness (5/τ by default).
        weights: ``(B, N)`` per-point weights, 0 for padding.

    Returns:
        ``(B, H)``.
    """
    inlier = torch.sigmoid(beta.view(-1, 1, 1) * (threshold.view(-1, 1, 1) - distance))  # (B, H, N)
    return (inlier * weights.unsqueeze(1)).sum(-1)


_NEGLIGIBLE = 1e-10  # score gradients below this fraction of a cloud's largest are skipped in backward
_MIN_GRADIENT_SQ = 1e-9  # floor of ‖∇f‖² in the differentiable mode (normalised units): finite gradients


class _FusedSoftScore(torch.autograd.Function):
    """``Σᵢ wᵢ σ(a − b·|fᵢ|/‖∇fᵢ‖)`` per hypothesis, from the paired coefficients ``[θ, θ_∇]`` and the design.

    The same value as `soft_inlier_scores` on Sampson distances (a = βτ, b = β), computed hypothesis chunk by
    chunk: the chunk's product with the design, its soft inliers and (in backward) its gradients all stay in
    cache and no ``(B, H, N)`` tensor is ever stored — on CPU the passes over memory, not the arithmetic, are
    what costs. ``paired (B, H, 2, P)`` keeps each hypothesis's two rows adjacent, so one matrix product per
    chunk serves f and ‖∇f‖² alike (forward and backward), and gradients nobody asked for are not computed.
    """

    @staticmethod
    def forward(ctx, paired, design, a, b, weights, chunk):
        num_hypotheses = paired.shape[1]
        score = paired.new_empty(paired.shape[0], num_hypotheses)
        column = weights.unsqueeze(-1)  # (B, N, 1)
        for start in range(0, num_hypotheses, chunk):
            stop = min(start + chunk, num_hypotheses)
            s = _soft_chunk(paired, design, a, b, start, stop)[0]
            score[:, start:stop] = (s @ column).squeeze(-1)
        ctx.save_for_backward(paired, design, a, b, weights)
        ctx.chunk = chunk
        return score

    @staticmethod
    def backward(ctx, grad_score):
        paired, design, a, b, weights = ctx.saved_tensors
        need_paired, need_design, need_a, need_b, need_w = ctx.needs_input_grad[:5]
        full_paired = paired
        # Only hypotheses whose score gradient is within 1e-10 of the cloud's largest matter: under a sharp
        # softmax (α = 1000) that is the few near the best, so backward gathers them and skips the rest.
        magnitude = grad_score.abs()
        keep = magnitude > _NEGLIGIBLE * magnitude.amax(-1, keepdim=True)
        width = int(keep.sum(-1).max())
        order = None
        if 0 < width < paired.shape[1]:
            order = magnitude.topk(width, dim=1).indices  # (B, width)
            paired = paired.gather(1, order.view(*order.shape, 1, 1).expand(-1, -1, *paired.shape[2:]))
            grad_score = torch.where(keep.gather(1, order), grad_score.gather(1, order), 0.0)
        batch, num_hypotheses, _, num_coeffs = paired.shape
        num_points = design.shape[1]
        grad_paired = torch.zeros_like(paired) if need_paired else None
        grad_design = torch.zeros_like(design) if need_design else None
        grad_a = torch.zeros_like(a) if need_a else None
        grad_b = torch.zeros_like(b) if need_b else None
        grad_w = torch.zeros_like(weights) if need_w else None
        for start in range(0, num_hypotheses, ctx.chunk):
            stop = min(start + ctx.chunk, num_hypotheses)
            s, inverse, distance, values = _soft_chunk(paired, design, a, b, start, stop, keep=True)
            g_score = grad_score[:, start:stop].unsqueeze(1)  # (B, 1, h)
            if need_w:
                grad_w += (g_score @ s).squeeze(1)
            s.sub_(s.square()).mul_(g_score.transpose(1, 2)).mul_(weights.unsqueeze(1))  # ∂L/∂(a − b·d)
            if need_a:
                grad_a += s.sum((1, 2))
            if need_b:
                grad_b -= torch.bmm(s.view(batch, 1, -1), distance.view(batch, -1, 1)).view(batch)
            if not (need_paired or need_design):
                continue
            s.mul_(-b.view(-1, 1, 1))  # ∂L/∂d
            f, g = values[:, :, 0], values[:, :, 1]
            grad_values = torch.empty_like(values)  # (B, h, 2, N): ∂L/∂f and ∂L/∂‖∇f‖², paired like the rows
            torch.mul(torch.copysign(inverse, f), s, out=grad_values[:, :, 0])  # ∂d/∂f = sign(f)/‖∇f‖
            grad_g = distance.mul_(inverse).mul_(inverse).mul_(s).mul_(-0.5).masked_fill_(g < _MIN_GRADIENT_SQ, 0.0)
            grad_values[:, :, 1] = grad_g
            flat = grad_values.view(batch, -1, num_points)  # (B, 2h, N)
            if need_paired:
                grad_paired[:, start:stop] = (flat @ design).view(batch, stop - start, 2, num_coeffs)
            if need_design:
                grad_design += flat.transpose(1, 2) @ paired[:, start:stop].reshape(batch, -1, num_coeffs)
        if need_paired and order is not None:
            compact, grad_paired = grad_paired, torch.zeros_like(full_paired)
            grad_paired.scatter_(1, order.view(*order.shape, 1, 1).expand(-1, -1, *compact.shape[2:]), compact)
        return grad_paired, grad_design, grad_a, grad_b, grad_w, None


def _soft_chunk(paired, design, a, b, start, stop, keep: bool = False):
    """σ(a − b·d) ``(B, h, N)`` for hypotheses ``start:stop`` (with ``keep``, also 1/‖∇f‖, d and the products)."""
    batch, num_coeffs = paired.shape[0], paired.shape[-1]
    rows = paired[:, start:stop].reshape(batch, -1, num_coeffs)  # (B, 2h, P): θ₀, θ∇₀, θ₁, θ∇₁, ...
    values = (rows @ design.transpose(1, 2)).view(batch, stop - start, 2, -1)  # (B, h, 2, N)
    f, g = values[:, :, 0], values[:, :, 1]
    inverse = g.clamp_min(_MIN_GRADIENT_SQ).rsqrt_()
    distance = f.abs().mul_(inverse)
    argument = distance.clone() if keep else distance
    s = argument.mul_(-b.view(-1, 1, 1)).add_(a.view(-1, 1, 1)).sigmoid_()
    return s, inverse, distance, values


def fused_soft_scores(
    design: Tensor, coefficients: Tensor, threshold: Tensor, beta: Tensor, weights: Tensor, chunk: int = 32
) -> Tensor:
    """`soft_inlier_scores` of Sampson distances straight from the design and coefficients, ``(B, H)``."""
    paired = torch.stack([coefficients, gradient_norm_quadric(coefficients)], dim=2)  # (B, H, 2, P)
    return _FusedSoftScore.apply(paired, design, beta * threshold, beta, weights, chunk)


@dataclass
class SoftFit(EllipsoidFit):
    """An `EllipsoidFit` whose ``volume`` is the differentiable expectation over hypotheses, plus:

    Attributes:
        volume_std: ``(B,)`` m³, spread of the hypotheses' volumes under their weights (a confidence).
        hypothesis_weights: ``(B, H')`` softmax weights (drawn hypotheses, then refits).
        hypothesis_volumes: ``(B, H')`` m³ (0 where invalid).
        log_prob: ``(B,)`` log-probability of the drawn samples under the sampling logits (REINFORCE), or 0.
    """

    volume_std: Tensor = None
    hypothesis_weights: Tensor = None
    hypothesis_volumes: Tensor = None
    log_prob: Tensor = None


class SoftRansacEllipsoid(nn.Module):
    """Differentiable batched RANSAC for ellipsoids (DSAC-style soft selection over quadric hypotheses).

    Each cloud draws H nine-point samples (uniformly, or from per-point ``logits`` by Gumbel top-k), solves
    them, keeps the real ellipsoids that pass the axis filters, scores each by the soft inlier count
    ``Σ wᵢ σ(β(τ − dᵢ))`` on Sampson distances, weights them by ``softmax(α · score / Σw)`` and returns the
    expected volume (from the coefficients, no eigenvectors) and its standard deviation. The ``refit_top``
    best hypotheses are refitted by least squares weighted by their soft inliers and join the pool. Gradients
    reach the points, the per-point weights and (Gumbel straight-through, or REINFORCE via ``log_prob``) the
    sampling logits. As α and β grow it selects what the hard fitter selects from the same samples.

    Args:
        num_hypotheses: H per cloud.
        threshold: τ in metres. beta: sigmoid sharpness in 1/metres (default 5/τ).
        alpha: softmax temperature on the normalised soft score (> 0).
        sampling: ``uniform``, ``gumbel`` (straight-through) or ``reinforce``.
        refit_top: hypotheses refitted on their soft inliers (0: none).
        refit_iterations: soft refits in a row for each of them (converging further than the hard
            fitter's 3 + 1 keep-if-better steps).
        max_axis_ratio, max_axis_factor, min_semiaxis, max_semiaxis: the hard fitter's filters.
    """

    def __init__(
        self,
        num_hypotheses: int = 256,
        threshold: float = 0.002,
        beta: float | None = None,
        alpha: float = 1000.0,
        sampling: str = "uniform",
        refit_top: int = 4,
        refit_iterations: int = 5,
        max_axis_ratio: float = 2.0,
        max_axis_factor: float = 5.0,
        min_semiaxis: float | None = None,
        max_semiaxis: float | None = None,
    ):
        super().__init__()
        _check_positive("threshold", threshold)
        _check_positive("alpha", alpha)
        _check_positive("beta", beta, allow_none=True)
        if sampling not in SAMPLINGS:
            raise ValueError(f"unknown sampling {sampling!r}; valid samplings: {list(SAMPLINGS)}")
        if num_hypotheses < 1 or refit_top < 0 or refit_iterations < 1:
            raise ValueError(
                "num_hypotheses and refit_iterations must be ≥ 1 and refit_top ≥ 0, "
                f"got {num_hypotheses}, {refit_iterations}, {refit_top}"
            )
        self.num_hypotheses, self.threshold, self.beta, self.alpha = num_hypotheses, threshold, beta, alpha
        self.sampling, self.refit_top, self.refit_iterations = sampling, refit_top, refit_iterations
        self.filters = (max_axis_ratio, max_axis_factor, min_semiaxis, max_semiaxis)
        self.dim, self.sample_size = 3, num_coefficients(3) - 1

    def settings(self) -> dict:
        """The fitter's settings as plain values (what `export.soft_ransac_np.SoftRansacNumpy` takes)."""
        ratio, factor, low, high = self.filters
        return {
            "num_hypotheses": self.num_hypotheses,
            "threshold": self.threshold,
            "alpha": self.alpha,
            "beta": self.beta,
            "refit_top": self.refit_top,
            "refit_iterations": self.refit_iterations,
            "max_axis_ratio": ratio,
            "max_axis_factor": factor,
            "min_semiaxis": low,
            "max_semiaxis": high,
        }

    def forward(
        self,
        points: Tensor,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
        weights: Tensor | None = None,
        logits: Tensor | None = None,
        threshold: Tensor | None = None,
    ) -> SoftFit:
        """Fit every cloud softly.

        Args:
            points: ``(B, N, 3)`` metres (differentiable). mask: ``(B, N)`` bool.
            generator: seeds the samples (and the Gumbel noise).
            weights: ``(B, N)`` non-negative per-point weights (default 1); a cloud whose weights sum to 0 is
                an error.
            logits: ``(B, N)`` sampling logits, needed by ``gumbel`` and ``reinforce`` sampling.
            threshold: ``(B,)`` per-cloud τ in metres (> 0, differentiable) instead of the module's; β follows
                it as 5/τ unless ``beta`` was given.

        Returns:
            `SoftFit`; clouds with no valid hypothesis have ``found=False`` and ``volume`` 0 (never NaN, so a
            loss can mask them out without NaN gradients).
        """
        prepared = prepare_points(points, mask, self.dim, self.sample_size)
        point_weights = self._point_weights(weights, prepared)
        design = _far_design(prepared)  # (B, N, P)
        batch, num_points, num_coeffs = design.shape
        index, sample_weight, log_prob = self._sample(prepared, logits, generator)  # (B, H, K)
        rows = design.gather(1, index.reshape(batch, -1, 1).expand(-1, -1, num_coeffs))
        rows = rows.view(batch, self.num_hypotheses, self.sample_size, num_coeffs) * sample_weight.unsqueeze(-1)
        coeffs, ok = solve_minimal_differentiable(rows)  # (B, H, P); singular samples: ok False, no gradient
        spread = _spread(prepared)
        valid = ok & axis_filter(coeffs, spread, prepared.scale, *self.filters) & prepared.enough.unsqueeze(-1)
        coeffs = torch.where(valid.unsqueeze(-1), coeffs, _unit_sphere_like(coeffs))  # finite everywhere
        if threshold is None:
            tau = (self.threshold / prepared.scale).to(design.dtype)  # (B,) normalised
        else:
            if threshold.shape != prepared.scale.shape or not bool((threshold > 0).all()):
                raise ValueError(f"threshold must be a positive ({batch},) tensor, got shape {tuple(threshold.shape)}")
            tau = (threshold / prepared.scale).to(design.dtype)
        beta = (5.0 / tau) if self.beta is None else self.beta * prepared.scale.to(design.dtype)
        score = fused_soft_scores(design, coeffs, tau, beta, point_weights)  # (B, H)
        if self.refit_top:
            top = torch.where(valid, score, torch.full_like(score, -torch.inf)).topk(
                min(self.refit_top, self.num_hypotheses), dim=1
            )
            refit = coeffs.gather(1, top.indices.unsqueeze(-1).expand(-1, -1, num_coeffs))
            refit_valid = torch.isfinite(top.values)
            for _ in range(self.refit_iterations):  # iterated, like the hard fitter's local optimisation
                refit, refit_ok = self._soft_refit(design, refit, tau, beta, point_weights)
                refit_valid = refit_valid & refit_ok & axis_filter(refit, spread, prepared.scale, *self.filters)
                refit = torch.where(refit_valid.unsqueeze(-1), refit, _unit_sphere_like(refit))
            coeffs = torch.cat([coeffs, refit], dim=1)
            valid = torch.cat([valid, refit_valid], dim=1)
            score = torch.cat([score, fused_soft_scores(design, refit, tau, beta, point_weights)], dim=1)
        found = valid.any(1)
        logit = self.alpha * score / point_weights.sum(-1, keepdim=True)
        logit = torch.where(valid, logit, torch.full_like(logit, -torch.inf))
        # a cloud without any valid hypothesis gets a flat softmax (then zeroed): all −inf would give NaN
        probability = torch.softmax(torch.where(found.unsqueeze(1), logit, torch.zeros_like(logit)), dim=1)
        probability = torch.where(valid & found.unsqueeze(1), probability, torch.zeros_like(probability))
        safe = torch.where(valid.unsqueeze(-1), coeffs, _unit_sphere_like(coeffs))
        volumes = quadric_volume(safe) * prepared.scale.unsqueeze(-1).to(design.dtype) ** 3  # (B, H') m³
        volumes = torch.where(valid, volumes, torch.zeros_like(volumes))
        expected = (probability * volumes).sum(1)
        variance = (probability * (volumes - expected.unsqueeze(1)).square()).sum(1)
        best = probability.argmax(1)
        hard = coeffs.gather(1, best.view(-1, 1, 1).expand(-1, 1, num_coeffs))[:, 0].detach()
        with torch.no_grad():
            inliers = inlier_mask(design, hard.unsqueeze(1), tau.square(), "sampson")[:, 0] & prepared.mask
        drawn = torch.full((batch,), self.num_hypotheses, dtype=torch.long, device=design.device)
        fit = fit_from_normalized(hard, prepared, inliers, found, drawn, valid[:, : self.num_hypotheses].sum(1))
        values = {f.name: getattr(fit, f.name) for f in fields(EllipsoidFit)}
        values["volume"] = expected
        return SoftFit(
            **values,
            volume_std=variance.clamp_min(1e-30).sqrt() * found,
            hypothesis_weights=probability,
            hypothesis_volumes=volumes,
            log_prob=log_prob,
        )

    @staticmethod
    def _soft_refit(design, coefficients, tau, beta, point_weights) -> tuple[Tensor, Tensor]:
        """Least squares weighted by each hypothesis's soft inliers (Sampson-weighted, as the hard LO step)."""
        distance = _sampson(design, coefficients)
        soft = torch.sigmoid(beta.view(-1, 1, 1) * (tau.view(-1, 1, 1) - distance))
        grad_sq = gradient_norm_quadric(coefficients) @ design.transpose(1, 2)
        refit, ok = weighted_refit(design, soft * point_weights.unsqueeze(1) / grad_sq.clamp_min(1e-6), ridge=1e-10)
        return refit.to(design.dtype), ok

    def _point_weights(self, weights: Tensor | None, prepared: PreparedPoints) -> Tensor:
        mask = prepared.mask.to(prepared.normalized.dtype)
        if weights is None:
            return mask
        if weights.shape != prepared.mask.shape:
            raise ValueError(f"weights must have shape {tuple(prepared.mask.shape)}, got {tuple(weights.shape)}")
        if bool((weights < 0).any()):
            raise ValueError("weights must be non-negative")
        weights = weights.to(mask.dtype) * mask
        empty = (weights.sum(-1) <= 0).nonzero().flatten().tolist()
        if empty:
            raise ValueError(f"point weights sum to 0 in clouds {empty}; give every cloud some weight")
        return weights

    def _sample(self, prepared: PreparedPoints, logits: Tensor | None, generator):
        """Sample indices ``(B, H, K)``, a per-row factor for straight-through gradients, and log-probabilities."""
        batch, num_points = prepared.mask.shape
        dtype = prepared.normalized.dtype
        ones = torch.ones(batch, self.num_hypotheses, self.sample_size, dtype=dtype, device=prepared.mask.device)
        zero = torch.zeros(batch, dtype=dtype, device=prepared.mask.device)
        if self.sampling == "uniform":
            return sample_subsets(prepared.mask, self.num_hypotheses, self.sample_size, generator), ones, zero
        if logits is None or logits.shape != prepared.mask.shape:
            got = None if logits is None else tuple(logits.shape)
            raise ValueError(f"{self.sampling} sampling needs logits of shape {tuple(prepared.mask.shape)}, got {got}")
        masked = torch.where(prepared.mask, logits.to(dtype), torch.full_like(logits, -torch.inf, dtype=dtype))
        uniform = torch.rand(
            batch, self.num_hypotheses, num_points, generator=generator, dtype=dtype, device=logits.device
        ).clamp(1e-12, 1 - 1e-12)
        perturbed = masked.unsqueeze(1) - torch.log(-torch.log(uniform))  # Gumbel top-k = Plackett-Luce samples
        index = perturbed.topk(self.sample_size, dim=-1).indices  # (B, H, K)
        chosen = masked.unsqueeze(1).expand(-1, self.num_hypotheses, -1).gather(-1, index)  # (B, H, K)
        if self.sampling == "gumbel":
            soft = torch.softmax(perturbed, dim=-1).gather(-1, index)
            return index, 1 + soft - soft.detach(), zero  # value 1, gradient of the soft sample
        # Plackett-Luce log-probability of the ordered sample, for REINFORCE with a baseline
        remaining = torch.logsumexp(masked, dim=-1, keepdim=True).unsqueeze(1).expand(-1, self.num_hypotheses, 1)
        log_prob = []
        removed = torch.full_like(remaining, -torch.inf)
        for step in range(self.sample_size):
            current = chosen[..., step : step + 1]
            normaliser = _log_sub_exp(remaining, removed)
            log_prob.append(current - normaliser)
            removed = torch.logaddexp(removed, current)
        return index, ones, torch.cat(log_prob, -1).sum((1, 2))


def _sampson(design: Tensor, coefficients: Tensor) -> Tensor:
    """Sampson distances ``(B, L, N)`` for a few hypotheses, with the differentiable mode's gradient floor."""
    return squared_residuals(design, coefficients, "sampson", _MIN_GRADIENT_SQ).clamp_min(1e-12).sqrt()


def _log_sub_exp(a: Tensor, b: Tensor) -> Tensor:
    """log(exp(a) − exp(b)) for a ≥ b."""
    return a + torch.log1p(-torch.exp((b - a).clamp(max=-1e-12)))


def _unit_sphere_like(coefficients: Tensor) -> Tensor:
    sphere = torch.zeros_like(coefficients)
    sphere[..., :3] = 1.0
    sphere[..., -1] = -1.0
    return sphere


register_model("ransac", kind="fitter")(RansacEllipsoid)
register_model("soft_ransac", kind="fitter")(SoftRansacEllipsoid)
register_model("ransac_ellipse", kind="fitter")(RansacEllipse)


def ransac_naive(
    points: np.ndarray,
    subsets: np.ndarray,
    threshold: float = 0.002,
    residual: str = "sampson",
    max_axis_ratio: float = 2.0,
    max_axis_factor: float = 5.0,
) -> dict:
    """The thesis's RANSAC written literally: one Python iteration per hypothesis, numpy only.

    The reference for tests and the speed benchmark. It uses the same normalisation and the same minimal
    samples (``subsets``, e.g. from `sample_subsets`) as `RansacEllipsoid` without local optimisation.

    Args:
        points: ``(N, d)`` valid points, metres.
        subsets: ``(H, K)`` indices of the minimal samples.

    Returns:
        dict with ``coefficients`` (normalised frame), ``inliers (N,)``, ``num_inliers``, ``num_valid``,
        ``center``, ``semiaxes`` (metres, descending) and ``found``.
    """
    points = np.asarray(points, dtype=np.float64)
    dim = points.shape[1]
    centroid = points.mean(0)
    scale = np.sqrt(((points - centroid) ** 2).sum(1).mean())
    normalized = (points - centroid) / scale
    spread = (normalized.max(0) - normalized.min(0)).max()
    design = monomials(torch.from_numpy(normalized)).numpy()
    tau_sq = (threshold / scale) ** 2
    best = {"key": -np.inf, "coefficients": None, "inliers": np.zeros(len(points), bool), "num_valid": 0}
    for subset in subsets:
        rows = design[subset]
        try:
            theta = np.linalg.solve(rows[:, :-1], np.ones(len(subset)))
        except np.linalg.LinAlgError:
            continue
        coefficients = np.append(theta, -1.0)
        if not np.all(np.isfinite(coefficients)) or not _naive_is_ellipsoid(coefficients, dim):
            continue
        semiaxes = _naive_semiaxes(coefficients, dim)
        if semiaxes is None or semiaxes[0] > max_axis_ratio * semiaxes[-1] or semiaxes[0] > max_axis_factor * spread:
            continue
        best["num_valid"] += 1
        value = design @ coefficients
        if residual == "sampson":
            matrix = coefficients_matrix_np(coefficients, dim)
            gradient = 2 * (np.c_[normalized, np.ones(len(points))] @ matrix[:dim].T)
            residual_sq = value**2 / np.maximum((gradient**2).sum(1), np.finfo(float).tiny)
        else:
            residual_sq = (value / np.linalg.norm(coefficients)) ** 2
        inliers = residual_sq < tau_sq
        key = inliers.sum() - residual_sq[inliers].sum() / (len(points) * tau_sq)
        if key > best["key"]:
            best.update(key=key, coefficients=coefficients, inliers=inliers)
    found = best["coefficients"] is not None
    result = {"found": found, "inliers": best["inliers"], "num_inliers": int(best["inliers"].sum())}
    result["num_valid"] = best["num_valid"]
    result["coefficients"] = best["coefficients"]
    if found:
        matrix = coefficients_matrix_np(best["coefficients"], dim)
        center = -np.linalg.solve(matrix[:dim, :dim], matrix[:dim, dim])
        result["center"] = centroid + scale * center
        result["semiaxes"] = scale * _naive_semiaxes(best["coefficients"], dim)
    return result


def coefficients_matrix_np(coefficients: np.ndarray, dim: int) -> np.ndarray:
    """`models.ops.coefficients_to_matrix` on a numpy vector, for the naive reference."""
    return coefficients_to_matrix(torch.from_numpy(np.asarray(coefficients, dtype=np.float64))).numpy()


def _naive_is_ellipsoid(coefficients: np.ndarray, dim: int) -> bool:
    unit = coefficients / np.linalg.norm(coefficients)
    matrix = coefficients_matrix_np(unit, dim)
    shape = matrix[:dim, :dim]
    i1, i3, i4 = np.trace(shape), np.linalg.det(shape), np.linalg.det(matrix)
    if dim == 2:
        return i3 > 1e-10 and i1 * i4 < -1e-10
    i2 = sum(np.linalg.det(shape[np.ix_([a, b], [a, b])]) for a, b in ((0, 1), (0, 2), (1, 2)))
    return i2 > 1e-10 and i1 * i3 > 1e-10 and i4 < -1e-10


def _naive_semiaxes(coefficients: np.ndarray, dim: int):
    matrix = coefficients_matrix_np(coefficients, dim)
    if np.trace(matrix[:dim, :dim]) < 0:
        matrix = -matrix
    shape = matrix[:dim, :dim]
    center = -np.linalg.solve(shape, matrix[:dim, dim])
    radius_sq = -(matrix[dim, dim] + matrix[:dim, dim] @ center)
    eigenvalues = np.linalg.eigvalsh(shape)
    if radius_sq <= 0 or eigenvalues[0] <= 0:
        return None
    return np.sqrt(radius_sq / eigenvalues)  # descending, eigenvalues ascending


def search_threshold(
    fitter: RansacEllipsoid,
    batches: Iterable[tuple[Tensor, Tensor, dict]],
    thresholds: Iterable[float],
    metric: str = "iou",
    seed: int = 0,
) -> tuple[float, dict[float, float]]:
    """The threshold that maximises mean IoU (``metric="iou"``) or minimises mean relative volume error
    (``metric="rve"``) over a dataset.

    Args:
        fitter: the fitter whose ``threshold`` is varied (restored afterwards).
        batches: ``(points, mask, truth)`` with truth holding ``center``, ``semiaxes``, ``rotation``, ``volume``.
        thresholds: candidates, metres.

    Returns:
        ``(best_threshold, {threshold: score})``; failed fits count as IoU 0 / relative error 1.
    """
    if metric not in ("iou", "rve"):
        raise ValueError(f"metric must be one of ['iou', 'rve'], got {metric!r}")
    batches = list(batches)
    thresholds = [float(t) for t in thresholds]
    for t in thresholds:
        _check_positive("threshold", t)
    original = fitter.threshold
    scores = {}
    try:
        for threshold in thresholds:
            fitter.threshold = threshold
            values = []
            for points, mask, truth in batches:
                fit = fitter(points, mask, generator=torch.Generator(points.device).manual_seed(seed))
                if metric == "iou":
                    fit = fit.to(torch.float64)
                    iou, _ = ellipsoid_iou(
                        fit.center,
                        fit.semiaxes,
                        fit.rotation,
                        truth["center"].double(),
                        truth["semiaxes"].double(),
                        truth["rotation"].double(),
                        generator=torch.Generator(points.device).manual_seed(seed),
                    )
                    values.append(torch.nan_to_num(iou, nan=0.0))
                else:
                    rve = ((fit.volume - truth["volume"]).abs() / truth["volume"]).clamp(max=1.0)
                    values.append(torch.nan_to_num(rve, nan=1.0))
            scores[threshold] = float(torch.cat(values).mean())
    finally:
        fitter.threshold = original
    pick = max if metric == "iou" else min
    return pick(scores, key=scores.get), scores

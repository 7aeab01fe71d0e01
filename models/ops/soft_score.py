"""Soft inlier scores of many quadric hypotheses, fused: ``Σᵢ wᵢ σ(β(τ − dᵢ))`` on Sampson distances.

`fused_soft_scores` never stores a ``(B, H, N)`` tensor (its own autograd function works hypothesis chunk by
chunk, forward and backward); `fused_soft_scores_naive` is the same formula written plainly, for the tests.
"""

from __future__ import annotations

import torch
from torch import Tensor

from greenhouse_vision.models.ops.hypotheses import squared_residuals
from greenhouse_vision.models.ops.quadric import gradient_norm_quadric

__all__ = ["MIN_GRADIENT_SQ", "fused_soft_scores", "fused_soft_scores_naive", "soft_inlier_scores"]

_NEGLIGIBLE = 1e-10  # score gradients below this fraction of a cloud's largest are skipped in backward
MIN_GRADIENT_SQ = 1e-9  # floor of ‖∇f‖² in the differentiable mode (normalised units): finite gradients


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
            grad_g = distance.mul_(inverse).mul_(inverse).mul_(s).mul_(-0.5).masked_fill_(g < MIN_GRADIENT_SQ, 0.0)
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
    inverse = g.clamp_min(MIN_GRADIENT_SQ).rsqrt_()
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


def fused_soft_scores_naive(
    design: Tensor, coefficients: Tensor, threshold: Tensor, beta: Tensor, weights: Tensor
) -> Tensor:
    """`fused_soft_scores` from the plain formula: Sampson distances ``(B, H, N)``, then `soft_inlier_scores`."""
    distance = squared_residuals(design, coefficients, "sampson", MIN_GRADIENT_SQ).clamp_min(1e-12).sqrt()
    return soft_inlier_scores(distance, threshold, beta, weights)

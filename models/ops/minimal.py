"""Quadrics through minimal samples: one batched K×K solve per sample, and its differentiable twin.

The clouds are centred on their centroid, so a fitted ellipsoid never passes through the origin and the constant
coefficient is never 0: fixing it to −1 turns the null-space problem into ``A x = 1`` with A the sample's
monomials without the constant column.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["solve_minimal", "solve_minimal_differentiable", "solve_minimal_naive"]


def solve_minimal(rows: Tensor) -> tuple[Tensor, Tensor]:
    """Quadrics through minimal samples, with the constant coefficient fixed to -1.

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


def solve_minimal_naive(rows: Tensor) -> tuple[Tensor, Tensor]:
    """`solve_minimal` one sample at a time with `torch.linalg.solve` (the reference for tests)."""
    flat = rows.reshape(-1, *rows.shape[-2:])
    solutions, oks = [], []
    for sample in flat:
        try:
            solution = torch.linalg.solve(sample[:, :-1], torch.ones(len(sample), dtype=rows.dtype))
            ok = bool(torch.isfinite(solution).all())
        except RuntimeError:  # singular
            solution, ok = torch.zeros(len(sample), dtype=rows.dtype), False
        solutions.append(torch.cat([solution if ok else torch.zeros_like(solution), solution.new_tensor([-1.0])]))
        oks.append(ok)
    return torch.stack(solutions).view(*rows.shape[:-2], -1), torch.tensor(oks).view(rows.shape[:-2])

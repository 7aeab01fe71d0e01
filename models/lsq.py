"""Least-squares ellipsoid baselines, batched over padded clouds.

- `AlgebraicEllipsoidFit` ("llsq"): Yury Petrov's MATLAB ``ellipsoid_fit`` (2015), the widely used algebraic fit
  with the trace of A fixed, solved through its normal equations.
- `DirectEllipsoidFit` ("direct"): Li & Griffiths (2004), "Least squares ellipsoid specific fitting", the
  generalised eigenproblem under the constraint ``kJ - I² = 1`` with k = 4, which always yields an ellipsoid
  (for axis ratios up to 2, the same bound as the RANSAC filter).
- `SphereFit` ("sphere"): linear least squares for a sphere.

All fit in the normalised frame (centroid, RMS radius) for conditioning and return `EllipsoidFit` in metres;
every valid point counts as an inlier.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from greenhouse_vision.models.ellipsoid import fit_from_normalized, prepare_points
from greenhouse_vision.models.ops import ellipsoid_to_quadric
from greenhouse_vision.models.registry import register_model

__all__ = ["AlgebraicEllipsoidFit", "DirectEllipsoidFit", "SphereFit"]


def _weighted_lstsq(design: Tensor, target: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """``argmin Σ wᵢ (Dᵢθ - tᵢ)²`` per batch; design ``(B, N, K)``, target/weights ``(B, N)``."""
    weighted = design * weights.unsqueeze(-1)
    normal = weighted.transpose(1, 2) @ design  # (B, K, K)
    rhs = weighted.transpose(1, 2) @ target.unsqueeze(-1)  # (B, K, 1)
    solution, info = torch.linalg.solve_ex(normal, rhs)
    solution = solution.squeeze(-1)
    ok = (info == 0) & torch.isfinite(solution).all(-1)
    return torch.where(ok.unsqueeze(-1), solution, torch.zeros_like(solution)), ok


class _LeastSquaresFit(nn.Module):
    min_points = 9

    def _coefficients(self, points: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    @torch.no_grad()
    def forward(self, points: Tensor, mask: Tensor | None = None, generator: torch.Generator | None = None):
        """Fit one ellipsoid per cloud; ``generator`` is accepted for interface parity and unused."""
        prepared = prepare_points(points, mask, 3, self.min_points)
        x = prepared.normalized.to(torch.float64)
        coefficients, ok = self._coefficients(x, prepared.mask.to(torch.float64))
        batch = points.shape[0]
        zero = torch.zeros(batch, dtype=torch.long, device=points.device)
        return fit_from_normalized(coefficients, prepared, prepared.mask, ok & prepared.enough, zero, zero)


@register_model("llsq", kind="fitter")
class AlgebraicEllipsoidFit(_LeastSquaresFit):
    """Petrov's ``ellipsoid_fit`` (full 9-parameter mode): ``a+b+c`` fixed, regression on ``x²+y²+z²``."""

    def _coefficients(self, x: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
        px, py, pz = x.unbind(-1)
        design = torch.stack(
            [
                px * px + py * py - 2 * pz * pz,
                px * px + pz * pz - 2 * py * py,
                2 * px * py,
                2 * px * pz,
                2 * py * pz,
                2 * px,
                2 * py,
                2 * pz,
                torch.ones_like(px),
            ],
            dim=-1,
        )  # (B, N, 9)
        target = px * px + py * py + pz * pz
        u, ok = _weighted_lstsq(design, target, weights)
        # Petrov's back-substitution: v(1..3) from u(1..2) with the trace constraint, the rest shifted.
        v1 = u[:, 0] + u[:, 1] - 1
        v2 = u[:, 0] - 2 * u[:, 1] - 1
        v3 = u[:, 1] - 2 * u[:, 0] - 1
        v = torch.stack([v1, v2, v3, u[:, 2], u[:, 3], u[:, 4], u[:, 5], u[:, 6], u[:, 7], u[:, 8]], dim=-1)
        # v is [a b c d e f g h i j] of a x² + ... + 2d xy + 2e xz + 2f yz + 2g x + 2h y + 2i z + j.
        coefficients = torch.cat([v[:, :3], 2 * v[:, 3:9], v[:, 9:]], dim=-1)
        return coefficients, ok


@register_model("direct", kind="fitter")
class DirectEllipsoidFit(_LeastSquaresFit):
    """Li & Griffiths (2004) ellipsoid-specific direct least squares, k = 4."""

    def __init__(self, k: float = 4.0):
        super().__init__()
        if not k > 0:
            raise ValueError(f"k must be positive, got {k!r}")
        self.k = k

    def _coefficients(self, x: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
        px, py, pz = x.unbind(-1)
        ones = torch.ones_like(px)
        # Li & Griffiths order: a x² + b y² + c z² + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z + d.
        design = torch.stack(
            [px * px, py * py, pz * pz, 2 * py * pz, 2 * px * pz, 2 * px * py, 2 * px, 2 * py, 2 * pz, ones], dim=-1
        ) * weights.sqrt().unsqueeze(-1)
        scatter = design.transpose(1, 2) @ design  # (B, 10, 10)
        s11, s12, s22 = scatter[:, :6, :6], scatter[:, :6, 6:], scatter[:, 6:, 6:]
        half = self.k / 2 - 1
        constraint = x.new_zeros(6, 6)
        constraint[:3, :3] = half
        constraint[0, 0] = constraint[1, 1] = constraint[2, 2] = -1
        constraint[3, 3] = constraint[4, 4] = constraint[5, 5] = -self.k
        eye = torch.eye(4, dtype=x.dtype, device=x.device)
        s22_inv_s21 = torch.linalg.solve_ex(s22 + 1e-12 * eye, s12.transpose(1, 2))[0]  # (B, 4, 6)
        reduced = s11 - s12 @ s22_inv_s21
        system = torch.linalg.solve(constraint, reduced)  # C⁻¹(S11 - S12 S22⁻¹ S21)
        eigenvalues, eigenvectors = torch.linalg.eig(system)
        real = eigenvalues.real.masked_fill(eigenvalues.imag.abs() > 1e-9 * eigenvalues.abs().clamp_min(1), -math.inf)
        pick = real.argmax(-1)  # the single positive eigenvalue
        v1 = eigenvectors.real.gather(2, pick.view(-1, 1, 1).expand(-1, 6, 1)).squeeze(-1)  # (B, 6)
        v2 = -(s22_inv_s21 @ v1.unsqueeze(-1)).squeeze(-1)  # (B, 4)
        a, b, c, f, g, h = v1.unbind(-1)
        p, q, r, d = v2.unbind(-1)
        coefficients = torch.stack([a, b, c, 2 * h, 2 * g, 2 * f, 2 * p, 2 * q, 2 * r, d], dim=-1)
        ok = torch.isfinite(coefficients).all(-1) & (real.amax(-1) > 0)
        return torch.where(ok.unsqueeze(-1), coefficients, torch.zeros_like(coefficients)), ok


@register_model("sphere", kind="fitter")
class SphereFit(_LeastSquaresFit):
    """Linear least-squares sphere: ``‖x‖² = 2cᵀx + (r² − ‖c‖²)``."""

    min_points = 4

    def _coefficients(self, x: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
        design = torch.cat([2 * x, torch.ones_like(x[..., :1])], dim=-1)  # (B, N, 4)
        solution, ok = _weighted_lstsq(design, x.square().sum(-1), weights)
        center, offset = solution[:, :3], solution[:, 3]
        radius = (offset + center.square().sum(-1)).clamp_min(1e-12).sqrt()
        eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(x.shape[0], 3, 3)
        coefficients = ellipsoid_to_quadric(center, radius.unsqueeze(-1).expand(-1, 3), eye)
        return coefficients, ok & (offset + center.square().sum(-1) > 0)

"""Batched quadric algebra for ellipsoids (3D) and ellipses (2D).

Coefficient order follows DESIGN.md:

- 3D, 10 coefficients: ``[x², y², z², xy, xz, yz, x, y, z, 1]``
- 2D, 6 coefficients: ``[x², y², xy, x, y, 1]``

A quadric ``f(x) = xᵀAx + bᵀx + j`` is also written as the symmetric ``(d+1, d+1)`` form
``M = [[A, b/2], [b/2ᵀ, j]]``. Every function is batched over arbitrary leading dimensions, keeps the
input's dtype and device, and is free of data-dependent Python control flow.
"""

from __future__ import annotations

import math
from itertools import combinations

import torch
from torch import Tensor

__all__ = [
    "num_coefficients",
    "dim_from_coefficients",
    "monomials",
    "coefficients_to_matrix",
    "matrix_to_coefficients",
    "ellipsoid_to_quadric",
    "quadric_to_ellipsoid",
    "quadric_invariants",
    "shape_invariants",
    "shape_eigenvalue_range",
    "is_ellipsoid",
    "quadric_volume",
    "gradient_norm_quadric",
    "algebraic_distance",
    "sampson_distance",
    "quadric_distance",
    "unit_ball_volume",
]

_NUM_COEFFICIENTS = {2: 6, 3: 10}
_DIM_FROM_COEFFICIENTS = {6: 2, 10: 3}


def num_coefficients(dim: int) -> int:
    """Number of quadric coefficients in ``dim`` dimensions (6 for conics, 10 for quadrics)."""
    if dim not in _NUM_COEFFICIENTS:
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    return _NUM_COEFFICIENTS[dim]


def dim_from_coefficients(coefficients: Tensor) -> int:
    """Spatial dimension implied by the last axis of ``coefficients`` (6 → 2, 10 → 3)."""
    count = coefficients.shape[-1]
    if count not in _DIM_FROM_COEFFICIENTS:
        raise ValueError(f"coefficients must have 6 (conic) or 10 (quadric) entries on the last axis, got {count}")
    return _DIM_FROM_COEFFICIENTS[count]


def unit_ball_volume(dim: int) -> float:
    """Volume of the unit ball: π in 2D, 4π/3 in 3D."""
    return math.pi ** (dim / 2) / math.gamma(dim / 2 + 1)


def _pairs(dim: int) -> list[tuple[int, int]]:
    return list(combinations(range(dim), 2))


def monomials(points: Tensor) -> Tensor:
    """Design vectors of points in DESIGN's coefficient order.

    Args:
        points: ``(..., d)`` with d = 2 or 3.

    Returns:
        ``(..., P)`` monomials, P = 6 or 10, so that ``monomials(x) @ coefficients`` is ``f(x)``.
    """
    dim = points.shape[-1]
    num_coefficients(dim)
    squares = [points[..., i] ** 2 for i in range(dim)]
    cross = [points[..., i] * points[..., j] for i, j in _pairs(dim)]
    linear = [points[..., i] for i in range(dim)]
    ones = [torch.ones_like(points[..., 0])]
    return torch.stack(squares + cross + linear + ones, dim=-1)


def coefficients_to_matrix(coefficients: Tensor) -> Tensor:
    """``(..., P)`` coefficients → ``(..., d+1, d+1)`` symmetric form M."""
    dim = dim_from_coefficients(coefficients)
    half = coefficients / 2
    if dim == 3:
        a, b, c, d, e, f, g, h, i, j = coefficients.unbind(-1)
        _, _, _, d2, e2, f2, g2, h2, i2, _ = half.unbind(-1)
        rows = [[a, d2, e2, g2], [d2, b, f2, h2], [e2, f2, c, i2], [g2, h2, i2, j]]
    else:
        a, b, c, d, e, f = coefficients.unbind(-1)
        _, _, c2, d2, e2, _ = half.unbind(-1)
        rows = [[a, c2, d2], [c2, b, e2], [d2, e2, f]]
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


def _det_sym3(a11, a22, a33, a12, a13, a23):
    return a11 * (a22 * a33 - a23 * a23) - a12 * (a12 * a33 - a13 * a23) + a13 * (a12 * a23 - a13 * a22)


def shape_invariants(coefficients: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Closed-form invariants and centre of a quadric, without LU or eigen-decompositions.

    Returns:
        ``I1 = tr A``, ``I2`` (sum of principal 2×2 minors; ``det A`` in 2D), ``I3 = det A``, ``I4 = det M``
        and ``adj(A)·(b/2)`` ``(..., d)``, so that the centre is ``-adj(A)(b/2) / I3``.
    """
    dim = dim_from_coefficients(coefficients)
    if dim == 3:
        a11, a22, a33, d, e, f, g, h, i, j = coefficients.unbind(-1)
        a12, a13, a23, p1, p2, p3 = d / 2, e / 2, f / 2, g / 2, h / 2, i / 2
        adj11, adj22, adj33 = a22 * a33 - a23 * a23, a11 * a33 - a13 * a13, a11 * a22 - a12 * a12
        adj12, adj13, adj23 = a13 * a23 - a12 * a33, a12 * a23 - a13 * a22, a12 * a13 - a11 * a23
        adj_p = torch.stack(
            [
                adj11 * p1 + adj12 * p2 + adj13 * p3,
                adj12 * p1 + adj22 * p2 + adj23 * p3,
                adj13 * p1 + adj23 * p2 + adj33 * p3,
            ],
            dim=-1,
        )
        i1 = a11 + a22 + a33
        i2 = adj11 + adj22 + adj33
        i3 = _det_sym3(a11, a22, a33, a12, a13, a23)
        i4 = j * i3 - (adj_p * torch.stack([p1, p2, p3], dim=-1)).sum(-1)
        return i1, i2, i3, i4, adj_p
    a11, a22, c, d, e, f = coefficients.unbind(-1)
    a12, p1, p2 = c / 2, d / 2, e / 2
    adj_p = torch.stack([a22 * p1 - a12 * p2, -a12 * p1 + a11 * p2], dim=-1)
    i3 = a11 * a22 - a12 * a12
    i4 = f * i3 - (adj_p * torch.stack([p1, p2], dim=-1)).sum(-1)
    return a11 + a22, i3, i3, i4, adj_p


def shape_eigenvalue_range(coefficients: Tensor) -> tuple[Tensor, Tensor]:
    """Smallest and largest eigenvalue of A, in closed form (trigonometric method for symmetric 3×3)."""
    dim = dim_from_coefficients(coefficients)
    if dim == 2:
        a11, a22, c = coefficients[..., 0], coefficients[..., 1], coefficients[..., 2] / 2
        mean = (a11 + a22) / 2
        radius = (((a11 - a22) / 2) ** 2 + c * c).sqrt()
        return mean - radius, mean + radius
    a11, a22, a33 = coefficients[..., 0], coefficients[..., 1], coefficients[..., 2]
    a12, a13, a23 = coefficients[..., 3] / 2, coefficients[..., 4] / 2, coefficients[..., 5] / 2
    q = (a11 + a22 + a33) / 3
    off = a12 * a12 + a13 * a13 + a23 * a23
    spread_sq = ((a11 - q) ** 2 + (a22 - q) ** 2 + (a33 - q) ** 2 + 2 * off) / 6
    tiny = torch.finfo(coefficients.dtype).tiny
    p = spread_sq.clamp_min(tiny).sqrt()
    r = _det_sym3(a11 - q, a22 - q, a33 - q, a12, a13, a23) / (2 * p**3)
    # a sphere's A is q·I: p³ underflows to 0 and r is 0/0; any angle gives the eigenvalue q then
    phi = torch.acos(r.nan_to_num(0.0).clamp(-1, 1)) / 3
    largest = q + 2 * p * torch.cos(phi)
    smallest = q + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    return smallest, largest


def matrix_to_coefficients(matrix: Tensor) -> Tensor:
    """``(..., d+1, d+1)`` symmetric form → ``(..., P)`` coefficients (inverse of `coefficients_to_matrix`)."""
    dim = matrix.shape[-1] - 1
    num_coefficients(dim)
    squares = [matrix[..., i, i] for i in range(dim)]
    cross = [matrix[..., i, j] + matrix[..., j, i] for i, j in _pairs(dim)]
    linear = [matrix[..., i, dim] + matrix[..., dim, i] for i in range(dim)]
    return torch.stack(squares + cross + linear + [matrix[..., dim, dim]], dim=-1)


def ellipsoid_to_quadric(center: Tensor, semiaxes: Tensor, rotation: Tensor) -> Tensor:
    """Ellipsoid (or ellipse) parameters → quadric coefficients with ``f(center) = -1``.

    Args:
        center: ``(..., d)``.
        semiaxes: ``(..., d)``, positive.
        rotation: ``(..., d, d)`` whose columns are the axis directions.

    Returns:
        ``(..., P)`` coefficients of ``(x - c)ᵀ R diag(1/a²) Rᵀ (x - c) - 1``.
    """
    shape = (rotation * semiaxes.reciprocal().square().unsqueeze(-2)) @ rotation.transpose(-1, -2)  # (..., d, d)
    half_linear = -(shape @ center.unsqueeze(-1)).squeeze(-1)  # (..., d)
    constant = (center * (shape @ center.unsqueeze(-1)).squeeze(-1)).sum(-1) - 1
    top = torch.cat([shape, half_linear.unsqueeze(-1)], dim=-1)
    bottom = torch.cat([half_linear, constant.unsqueeze(-1)], dim=-1).unsqueeze(-2)
    return matrix_to_coefficients(torch.cat([top, bottom], dim=-2))


def _oriented(coefficients: Tensor) -> Tensor:
    """Flip the sign so that trace(A) ≥ 0; the zero set is unchanged."""
    dim = dim_from_coefficients(coefficients)
    trace = coefficients[..., :dim].sum(-1, keepdim=True)
    return torch.where(trace < 0, -coefficients, coefficients)


def quadric_to_ellipsoid(coefficients: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Quadric coefficients → ellipsoid parameters (any scale or sign of the coefficients).

    Invalid (non-ellipsoid) quadrics give NaN semi-axes; check `is_ellipsoid` first where it matters.

    Args:
        coefficients: ``(..., P)``.

    Returns:
        ``center (..., d)``, ``semiaxes (..., d)`` sorted descending, ``rotation (..., d, d)`` with
        det = +1 whose columns are the matching axis directions.
    """
    dim = dim_from_coefficients(coefficients)
    matrix = coefficients_to_matrix(_oriented(coefficients))
    shape = matrix[..., :dim, :dim]
    half_linear = matrix[..., :dim, dim]
    # solve_ex does not raise on singular A (degenerate quadrics); those rows come out NaN/inf.
    center = -torch.linalg.solve_ex(shape, half_linear.unsqueeze(-1))[0].squeeze(-1)
    value_at_center = matrix[..., dim, dim] + (half_linear * center).sum(-1)  # f(c) < 0 for real ellipsoids
    eigenvalues, eigenvectors = torch.linalg.eigh(shape)  # ascending → semi-axes descending
    semiaxes = (-value_at_center.unsqueeze(-1) / eigenvalues).sqrt()
    det = torch.linalg.det(eigenvectors)
    flip = torch.ones_like(eigenvalues)
    flip[..., -1] = torch.where(det < 0, -1.0, 1.0)
    return center, semiaxes, eigenvectors * flip.unsqueeze(-2)


def quadric_invariants(coefficients: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Invariants of a quadric under rigid motion.

    Returns:
        ``I1 = tr A``, ``I2`` = sum of the principal 2×2 minors of A, ``I3 = det A``, ``I4 = det M``, each
        ``(...,)``. In 2D ``I2 = det A = I3``.
    """
    i1, i2, i3, i4, _ = shape_invariants(coefficients)
    return i1, i2, i3, i4


def is_ellipsoid(coefficients: Tensor, eps: float = 1e-10) -> Tensor:
    """True where the quadric is a real, non-degenerate ellipsoid (3D) or ellipse (2D).

    3D: ``I2 > 0``, ``I1·I3 > 0``, ``I4 < 0``. 2D: ``det A > 0``, ``tr A · det M < 0``. The coefficients are
    scaled to unit norm first, so the test is independent of their scale and sign; ``eps`` guards against
    calling a numerically degenerate quadric an ellipsoid.
    """
    dim = dim_from_coefficients(coefficients)
    unit = coefficients / coefficients.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(coefficients.dtype).tiny)
    i1, i2, i3, i4 = quadric_invariants(unit)
    finite = torch.isfinite(coefficients).all(-1)
    if dim == 3:
        return finite & (i2 > eps) & (i1 * i3 > eps) & (i4 < -eps)
    return finite & (i3 > eps) & (i1 * i4 < -eps)


def quadric_volume(coefficients: Tensor) -> Tensor:
    """Volume (3D) or area (2D) straight from the coefficients, without eigenvectors.

    ``V = ω_d · (-det M)^{d/2} / (det A)^{(d+1)/2}``; in 3D ``V = 4π/3 · √(-det M³) / det A²``. Differentiable,
    scale- and sign-invariant; NaN where the quadric is not a real ellipsoid (gradients stay finite there).

    Args:
        coefficients: ``(..., P)``.

    Returns:
        ``(...,)`` volume in the cube (square) of the coordinates' unit.
    """
    dim = dim_from_coefficients(coefficients)
    _, _, det_shape, det_form, _ = shape_invariants(_oriented(coefficients))
    neg_det_form = -det_form
    valid = (det_shape > 0) & (neg_det_form > 0)
    safe_shape = torch.where(valid, det_shape, torch.ones_like(det_shape))
    safe_form = torch.where(valid, neg_det_form, torch.ones_like(neg_det_form))
    volume = unit_ball_volume(dim) * safe_form ** (dim / 2) / safe_shape ** ((dim + 1) / 2)
    return torch.where(valid, volume, torch.full_like(volume, float("nan")))


def gradient_norm_quadric(coefficients: Tensor) -> Tensor:
    """Coefficients of the quadric ``g(x) = ‖∇f(x)‖²``.

    ``∇f = 2Ax + b`` is affine in x, so its squared norm is itself a quadric: ``[x;1]ᵀ GᵀG [x;1]`` with
    ``G = [2A, b]``. This lets ``f`` and ``‖∇f‖²`` for all hypotheses come out of one matrix product with the
    points' monomials.
    """
    dim = dim_from_coefficients(coefficients)
    matrix = coefficients_to_matrix(coefficients)
    jacobian = 2 * matrix[..., :dim, :]  # (..., d, d+1) = [2A, b]
    return matrix_to_coefficients(jacobian.transpose(-1, -2) @ jacobian)


def algebraic_distance(points: Tensor, coefficients: Tensor) -> Tensor:
    """``|f(x)|`` for coefficients scaled to unit norm.

    Args:
        points: ``(B, N, d)``.
        coefficients: ``(B, H, P)``.

    Returns:
        ``(B, H, N)``.
    """
    unit = coefficients / coefficients.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(coefficients.dtype).tiny)
    return (unit @ monomials(points).transpose(-1, -2)).abs()  # (B, H, N)


def sampson_distance(points: Tensor, coefficients: Tensor) -> Tensor:
    """First-order geometric distance ``|f(x)| / ‖∇f(x)‖`` in the points' unit.

    Args:
        points: ``(B, N, d)``.
        coefficients: ``(B, H, P)``.

    Returns:
        ``(B, H, N)``.
    """
    num_hypotheses = coefficients.shape[-2]
    stacked = torch.cat([coefficients, gradient_norm_quadric(coefficients)], dim=-2)  # (B, 2H, P)
    values = stacked @ monomials(points).transpose(-1, -2)  # (B, 2H, N)
    value, grad_sq = values[..., :num_hypotheses, :], values[..., num_hypotheses:, :]
    return value.abs() / grad_sq.clamp_min(torch.finfo(values.dtype).tiny).sqrt()


def quadric_distance(points: Tensor, coefficients: Tensor, residual: str = "sampson") -> Tensor:
    """Dispatch to `sampson_distance` or `algebraic_distance` by name."""
    if residual == "sampson":
        return sampson_distance(points, coefficients)
    if residual == "algebraic":
        return algebraic_distance(points, coefficients)
    raise ValueError(f"residual must be one of ['algebraic', 'sampson'], got {residual!r}")


# ---- naive twins: the same quantities from matrices, determinants, eigen-decompositions and autograd ----


def shape_invariants_naive(coefficients: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """`shape_invariants` from ``torch.linalg.det`` / ``trace`` of the matrix form and the adjugate from
    cofactors, one quadric at a time."""
    dim = dim_from_coefficients(coefficients)
    out = [[] for _ in range(5)]
    for theta in coefficients.reshape(-1, coefficients.shape[-1]):
        matrix = coefficients_to_matrix(theta)
        shape, half_b = matrix[:dim, :dim], matrix[:dim, dim]
        adjugate = torch.stack(
            [torch.stack([(-1) ** (r + c) * _minor(shape, c, r) for c in range(dim)]) for r in range(dim)]
        )
        minors = sum(_minor(shape, k, k) for k in range(dim)) if dim == 3 else torch.linalg.det(shape)
        values = (torch.trace(shape), minors, torch.linalg.det(shape), torch.linalg.det(matrix), adjugate @ half_b)
        for slot, value in enumerate(values):
            out[slot].append(value)
    shapes = [coefficients.shape[:-1]] * 4 + [coefficients.shape[:-1] + (dim,)]
    return tuple(torch.stack(values).reshape(shape) for values, shape in zip(out, shapes))


def _minor(matrix: Tensor, row: int, column: int) -> Tensor:
    """The determinant of ``matrix`` without ``row`` and ``column``."""
    rows = [r for r in range(len(matrix)) if r != row]
    columns = [c for c in range(len(matrix)) if c != column]
    return torch.linalg.det(matrix[rows][:, columns])


def shape_eigenvalue_range_naive(coefficients: Tensor) -> tuple[Tensor, Tensor]:
    """`shape_eigenvalue_range` from ``torch.linalg.eigvalsh`` of A."""
    dim = dim_from_coefficients(coefficients)
    eigenvalues = torch.linalg.eigvalsh(coefficients_to_matrix(coefficients)[..., :dim, :dim])
    return eigenvalues[..., 0], eigenvalues[..., -1]


def quadric_volume_naive(coefficients: Tensor) -> Tensor:
    """`quadric_volume` from the semi-axes: centre by a solve, ``r² = -f(centre)``, axes ``√(r² / λᵢ)``."""
    dim = dim_from_coefficients(coefficients)
    matrix = coefficients_to_matrix(_oriented(coefficients))
    shape, half_b = matrix[..., :dim, :dim], matrix[..., :dim, dim]
    center = -torch.linalg.solve(shape, half_b.unsqueeze(-1)).squeeze(-1)
    radius_sq = -(matrix[..., dim, dim] + (half_b * center).sum(-1))
    eigenvalues = torch.linalg.eigvalsh(shape)
    valid = (radius_sq > 0) & (eigenvalues[..., 0] > 0)
    semiaxes = (radius_sq.unsqueeze(-1) / eigenvalues).sqrt()
    volume = unit_ball_volume(dim) * semiaxes.prod(-1)
    return torch.where(valid, volume, torch.full_like(volume, float("nan")))


def gradient_norm_quadric_naive(coefficients: Tensor, points: Tensor) -> Tensor:
    """``‖∇f(x)‖²`` at ``points (N, d)`` for one quadric ``(P,)``, ∇f by autograd: what `gradient_norm_quadric`'s
    coefficients must evaluate to."""
    x = points.detach().clone().requires_grad_()
    value = (monomials(x) @ coefficients.detach()).sum()
    (gradient,) = torch.autograd.grad(value, x)
    return gradient.square().sum(-1)

"""Quadric algebra for the fitters, in numpy float64: monomials, invariants, the ellipsoid test, the shape and
size filter, volumes, solves, and the minimal samples.

Coefficients are ``[x², y², z², xy, xz, yz, x, y, z, 1]`` (DESIGN.md); arrays of them ``(..., 10)``. Every function
runs on one crop's hypotheses ``(H, 10)`` or a batch's ``(B, H, 10)`` alike.
"""

from __future__ import annotations

import math

import numpy as np

SAMPLE_SIZE = 9  # points per minimal sample (an ellipsoid has 9 degrees of freedom)
TINY = np.finfo(np.float64).tiny


def monomials(p: np.ndarray) -> np.ndarray:
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones_like(x)], -1)


def _det_sym3(a11, a22, a33, a12, a13, a23):
    return a11 * (a22 * a33 - a23 * a23) - a12 * (a12 * a33 - a13 * a23) + a13 * (a12 * a23 - a13 * a22)


def columns(c: np.ndarray) -> tuple[np.ndarray, ...]:
    """The ten coefficients of ``c (..., 10)`` as views (``np.moveaxis(c, -1, 0)`` unpacked, without its cost)."""
    return tuple(c[..., k] for k in range(c.shape[-1]))


def invariants(c: np.ndarray):
    """``I1, I2, I3 = det A, I4 = det M`` of coefficients ``(..., 10)`` (closed forms: no determinant routine)."""
    a11, a22, a33, d, e, f, g, h, i, j = columns(c)
    a12, a13, a23, p1, p2, p3 = d / 2, e / 2, f / 2, g / 2, h / 2, i / 2
    adj11, adj22, adj33 = a22 * a33 - a23 * a23, a11 * a33 - a13 * a13, a11 * a22 - a12 * a12
    adj12, adj13, adj23 = a13 * a23 - a12 * a33, a12 * a23 - a13 * a22, a12 * a13 - a11 * a23
    adj_p = (
        adj11 * p1 + adj12 * p2 + adj13 * p3,
        adj12 * p1 + adj22 * p2 + adj23 * p3,
        adj13 * p1 + adj23 * p2 + adj33 * p3,
    )
    i3 = _det_sym3(a11, a22, a33, a12, a13, a23)
    i4 = j * i3 - (adj_p[0] * p1 + adj_p[1] * p2 + adj_p[2] * p3)
    return a11 + a22 + a33, adj11 + adj22 + adj33, i3, i4


def oriented(c: np.ndarray) -> np.ndarray:
    return np.where(c[..., :3].sum(-1, keepdims=True) < 0, -c, c)


def is_ellipsoid(c: np.ndarray, eps: float = 1e-10) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        unit = c / np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), TINY)
        i1, i2, i3, i4 = invariants(unit)
        return np.isfinite(c).all(-1) & (i2 > eps) & (i1 * i3 > eps) & (i4 < -eps)


def axis_filter(c, spread, scale, max_ratio, max_factor, min_semiaxis, max_semiaxis) -> np.ndarray:
    """Real ellipsoids whose semi-axes pass the shape and size filters: largest ≤ ``max_ratio`` × smallest, largest
    ≤ ``max_factor`` × the cloud's ``spread``, and (× ``scale``, metres) within ``[min_semiaxis, max_semiaxis]``.
    Closed forms from one set of invariants of the unit-norm coefficients
    signed so that tr A ≥ 0, for the ellipsoid test, −f(centre) and the eigenvalue range (non-finite coefficients
    make them NaN, and every test fails)."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        norm = np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), TINY)
        unit = c / np.where(c[..., :3].sum(-1, keepdims=True) < 0, -norm, norm)
        trace, minors, det_shape, det_form = invariants(unit)
        eps = 1e-10
        valid = (minors > eps) & (trace * det_shape > eps) & (det_form < -eps)
        radius_sq = -det_form / np.where(valid, det_shape, 1.0)
        low, high = eigenvalue_range(trace, minors, det_shape)
        largest = np.sqrt(np.maximum(radius_sq / low, 0))
        smallest = np.sqrt(np.maximum(radius_sq / high, 0))
        valid &= (largest <= max_ratio * smallest) & (largest <= max_factor * spread[:, None])
        if min_semiaxis is not None:
            valid &= smallest * scale[:, None] >= min_semiaxis
        if max_semiaxis is not None:
            valid &= largest * scale[:, None] <= max_semiaxis
        return valid & np.isfinite(largest)


def eigenvalue_range(trace, minors, det):
    """The shape matrix's smallest and largest eigenvalue from its invariants: the smallest and largest root of
    ``λ³ − I1 λ² + I2 λ − I3`` by the trigonometric method."""
    q = trace / 3
    p = np.sqrt(np.maximum((trace * trace - 3 * minors) / 9, TINY))
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):  # a sphere: p³ underflows, r is 0/0
        r = (det + q * (2 * q * q - minors)) / (2 * p**3)
    phi = np.arccos(np.clip(np.where(np.isnan(r), 0.0, r), -1, 1)) / 3  # (nan_to_num's result, at a tenth the cost)
    return q + 2 * p * np.cos(phi + 2 * math.pi / 3), q + 2 * p * np.cos(phi)


def quadric_volume(c: np.ndarray) -> np.ndarray:
    _, _, det_shape, det_form = invariants(oriented(c))
    valid = (det_shape > 0) & (-det_form > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        volume = 4 / 3 * math.pi * np.where(valid, -det_form, 1.0) ** 1.5 / np.where(valid, det_shape, 1.0) ** 2
    return np.where(valid, volume, np.nan)


# `gradient_quadric`'s layouts: which coefficient fills each entry of G = [2A, b] (3 × 4) and its factor, and which
# entry of GᵀG (4 × 4, flattened) gives each coefficient of ‖∇f‖² and its factor
_G_INDEX = np.array([0, 3, 4, 6, 3, 1, 5, 7, 4, 5, 2, 8])
_G_SCALE = np.array([2.0, 1, 1, 1, 1, 2, 1, 1, 1, 1, 2, 1])
_M_INDEX = np.array([0, 5, 10, 1, 2, 6, 3, 7, 11, 15])
_M_SCALE = np.array([1.0, 1, 1, 2, 2, 2, 2, 2, 2, 1])


def gradient_quadric(c: np.ndarray) -> np.ndarray:
    """Coefficients of ‖∇f‖² (``[x;1]ᵀ GᵀG [x;1]`` with G = [2A, b])."""
    rows = (c[..., _G_INDEX] * _G_SCALE).reshape(*c.shape[:-1], 3, 4)  # (..., 3, 4) = [2A, b]
    m = np.swapaxes(rows, -1, -2) @ rows  # (..., 4, 4)
    return m.reshape(*c.shape[:-1], 16)[..., _M_INDEX] * _M_SCALE


def solve(matrix: np.ndarray, rhs: np.ndarray):
    """Batched ``matrix x = rhs`` with singular systems flagged (``ok`` False, x = 0) instead of raising."""
    singular = ~np.isfinite(matrix).all((-1, -2))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        singular |= np.abs(np.linalg.det(np.where(singular[..., None, None], np.eye(matrix.shape[-1]), matrix))) == 0
    safe = np.where(singular[..., None, None], np.eye(matrix.shape[-1]), matrix)
    solution = np.linalg.solve(safe, rhs[..., None])[..., 0]
    ok = ~singular & np.isfinite(solution).all(-1)
    return np.where(ok[..., None], solution, 0.0), ok


def fast_solve(matrix: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`solve` (singular systems: ``ok`` False, x = 0) with one LU for the usual batch that has no
    exactly singular system (numpy then raises, and the slower flagging solve takes over)."""
    if np.isfinite(matrix).all():
        try:
            with np.errstate(invalid="ignore", over="ignore"):
                solution = np.linalg.solve(matrix, rhs[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return solve(matrix, rhs)
        ok = np.isfinite(solution).all(-1)
        return np.where(ok[..., None], solution, 0.0), ok
    return solve(matrix, rhs)


def to_matrix(c: np.ndarray) -> np.ndarray:
    """`coefficients_to_matrix` for one quadric ``(10,)``: the symmetric form M ``(4, 4)``."""
    a11, a22, a33, d, e, f, g, h, i, j = c
    return np.array([[a11, d / 2, e / 2, g / 2], [d / 2, a22, f / 2, h / 2], [e / 2, f / 2, a33, i / 2],
                     [g / 2, h / 2, i / 2, j]])  # fmt: skip


def to_coefficients(m: np.ndarray) -> np.ndarray:
    """`matrix_to_coefficients` for one form ``(4, 4)``."""
    return np.array([m[0, 0], m[1, 1], m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1],
                     m[0, 3] + m[3, 0], m[1, 3] + m[3, 1], m[2, 3] + m[3, 2], m[3, 3]])  # fmt: skip


def metric_quadric(center, semiaxes, rotation) -> np.ndarray:
    """`ellipsoid_to_quadric` normalised to unit norm: the fit's quadric in metres, ``(10,)``."""
    shape = (rotation / semiaxes**2) @ rotation.T
    half = -shape @ center
    constant = center @ shape @ center - 1
    c = np.array([shape[0, 0], shape[1, 1], shape[2, 2], 2 * shape[0, 1], 2 * shape[0, 2], 2 * shape[1, 2],
                  2 * half[0], 2 * half[1], 2 * half[2], constant])  # fmt: skip
    return c / np.linalg.norm(c)


def lower_median(values: np.ndarray) -> float:
    """The lower of the two middle values (the median of an odd count; NaN for none)."""
    values = np.sort(np.asarray(values, dtype=np.float64)[~np.isnan(values)])
    return float(values[(len(values) - 1) // 2]) if len(values) else math.nan


# ---- minimal samples ----


def sample_subsets(mask: np.ndarray, num_subsets: int, rng: np.random.Generator, size: int = SAMPLE_SIZE) -> np.ndarray:
    """``(B, H, size)`` indices of distinct valid points per subset (Floyd's algorithm: each subset uniform among
    the valid points; a cloud with fewer valid points than ``size`` repeats them)."""
    batch = mask.shape[0]
    order = np.argsort(~mask, axis=1, kind="stable")
    count = np.maximum(mask.sum(1), size)
    positions = np.empty((batch, num_subsets, size), dtype=np.int64)
    for j in range(size):
        upper = (count - size + j)[:, None]
        draw = np.minimum((rng.random((batch, num_subsets)) * (upper + 1)).astype(np.int64), upper)
        if j:
            seen = (positions[..., :j] == draw[..., None]).any(-1)
            draw = np.where(seen, np.broadcast_to(upper, draw.shape), draw)
        positions[..., j] = draw
    positions = np.minimum(positions, np.maximum(mask.sum(1) - 1, 0)[:, None, None])
    return np.take_along_axis(order, positions.reshape(batch, -1), axis=1).reshape(batch, num_subsets, size)

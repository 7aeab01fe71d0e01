"""The differentiable RANSAC's forward pass in numpy, for the torch-free runtime (no gradients).

A line-for-line port of `models.soft_ransac.SoftRansacEllipsoid.forward` (uniform sampling) in float64, so that the
robot can run the hybrid model: its ONNX graph predicts the point weights, this fitter turns them into an
ellipsoid, and the graph's second pass adds the learned correction. The tests compare it with the torch fitter
on the same minimal samples, once per setting of `SoftRansacEllipsoid.settings()` changed from its default.

Why a port and not the fitter inside the ONNX graph: the graph would need the random subsets as an input, the
9×9 solves as an unrolled elimination (no batched ``solve`` in ONNX) and the refit's variable-size least squares;
those make a large, slow graph whose failures are hard to read, while this file is 300 lines that a test pins to
the torch code. Where each piece comes from:

| numpy (here)                          | torch                                                            |
|---------------------------------------|------------------------------------------------------------------|
| `sample_subsets`                      | `models.ops.sampling.sample_subsets` (same algorithm, own RNG)   |
| `SoftRansacNumpy.fit` normalisation   | `models.ellipsoid.prepare_points`                                |
| `_monomials`                          | `models.ops.quadric.monomials`                                   |
| `_solve` (minimal samples)            | `models.ops.minimal.solve_minimal_differentiable` (forward)      |
| `_invariants`, `_is_ellipsoid`        | `models.ops.quadric.shape_invariants`, `is_ellipsoid`            |
| `_eigenvalue_range_from_invariants`   | `models.ops.quadric.eigenvalue_range_from_invariants`            |
| `_axis_filter`                        | `models.ops.hypotheses.axis_filter`                              |
| `_gradient_quadric`                   | `models.ops.quadric.gradient_norm_quadric`                       |
| `_values`                             | the paired products in `models.ops.soft_score`                   |
| `SoftRansacNumpy._score`              | `models.ops.soft_score.fused_soft_scores` (forward)              |
| `_weighted_refit`                     | `models.ops.hypotheses.weighted_refit` (with the ridge)          |
| `_volume`                             | `models.ops.quadric.quadric_volume`                              |
| `_semiaxes`                           | `models.ops.quadric.quadric_to_ellipsoid` (semi-axes only)       |
| `_unit_sphere`                        | `models.soft_ransac._unit_sphere_like`                           |
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SoftRansacNumpy", "SoftFitNumpy", "sample_subsets"]

_SAMPLE = 9  # points per minimal sample
_MIN_GRADIENT_SQ = 1e-9
_TINY = np.finfo(np.float64).tiny


@dataclass
class SoftFitNumpy:
    """Per cloud: ``volume`` (expected, m³), ``volume_std`` (m³), ``semiaxes (B, 3)`` of the most likely
    hypothesis (metres, descending; NaN without a fit), ``num_inliers`` and ``found``."""

    volume: np.ndarray
    volume_std: np.ndarray
    semiaxes: np.ndarray
    num_inliers: np.ndarray
    found: np.ndarray


def sample_subsets(mask: np.ndarray, num_subsets: int, rng: np.random.Generator, size: int = _SAMPLE) -> np.ndarray:
    """``(B, H, size)`` indices of distinct valid points per subset (the algorithm of `models.ops.sample_subsets`)."""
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


def _monomials(p: np.ndarray) -> np.ndarray:
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones_like(x)], -1)


def _det_sym3(a11, a22, a33, a12, a13, a23):
    return a11 * (a22 * a33 - a23 * a23) - a12 * (a12 * a33 - a13 * a23) + a13 * (a12 * a23 - a13 * a22)


def _columns(c: np.ndarray) -> tuple[np.ndarray, ...]:
    """The ten coefficients of ``c (..., 10)`` as views (``np.moveaxis(c, -1, 0)`` unpacked, without its cost)."""
    return tuple(c[..., k] for k in range(c.shape[-1]))


def _invariants(c: np.ndarray):
    """``I1, I2, I3 = det A, I4 = det M`` of coefficients ``(..., 10)`` (closed forms, as the torch ops)."""
    a11, a22, a33, d, e, f, g, h, i, j = _columns(c)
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


def _oriented(c: np.ndarray) -> np.ndarray:
    return np.where(c[..., :3].sum(-1, keepdims=True) < 0, -c, c)


def _is_ellipsoid(c: np.ndarray, eps: float = 1e-10) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        unit = c / np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), _TINY)
        i1, i2, i3, i4 = _invariants(unit)
        return np.isfinite(c).all(-1) & (i2 > eps) & (i1 * i3 > eps) & (i4 < -eps)


def _axis_filter(c, spread, scale, max_ratio, max_factor, min_semiaxis, max_semiaxis) -> np.ndarray:
    """`models.ops.hypotheses.axis_filter` as it computes it: one set of invariants of the unit-norm coefficients
    signed so that tr A ≥ 0, for the ellipsoid test, −f(centre) and the eigenvalue range (non-finite coefficients
    make them NaN, and every test fails)."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        norm = np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), _TINY)
        unit = c / np.where(c[..., :3].sum(-1, keepdims=True) < 0, -norm, norm)
        trace, minors, det_shape, det_form = _invariants(unit)
        eps = 1e-10
        valid = (minors > eps) & (trace * det_shape > eps) & (det_form < -eps)
        radius_sq = -det_form / np.where(valid, det_shape, 1.0)
        low, high = _eigenvalue_range_from_invariants(trace, minors, det_shape)
        largest = np.sqrt(np.maximum(radius_sq / low, 0))
        smallest = np.sqrt(np.maximum(radius_sq / high, 0))
        valid &= (largest <= max_ratio * smallest) & (largest <= max_factor * spread[:, None])
        if min_semiaxis is not None:
            valid &= smallest * scale[:, None] >= min_semiaxis
        if max_semiaxis is not None:
            valid &= largest * scale[:, None] <= max_semiaxis
        return valid & np.isfinite(largest)


def _eigenvalue_range_from_invariants(trace, minors, det):
    """`models.ops.quadric.eigenvalue_range_from_invariants` (3D): the smallest and largest root of
    ``λ³ − I1 λ² + I2 λ − I3`` by the trigonometric method."""
    q = trace / 3
    p = np.sqrt(np.maximum((trace * trace - 3 * minors) / 9, _TINY))
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):  # a sphere: p³ underflows, r is 0/0
        r = (det + q * (2 * q * q - minors)) / (2 * p**3)
    phi = np.arccos(np.clip(np.where(np.isnan(r), 0.0, r), -1, 1)) / 3  # (nan_to_num's result, at a tenth the cost)
    return q + 2 * p * np.cos(phi + 2 * math.pi / 3), q + 2 * p * np.cos(phi)


def _volume(c: np.ndarray) -> np.ndarray:
    _, _, det_shape, det_form = _invariants(_oriented(c))
    valid = (det_shape > 0) & (-det_form > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        volume = 4 / 3 * math.pi * np.where(valid, -det_form, 1.0) ** 1.5 / np.where(valid, det_shape, 1.0) ** 2
    return np.where(valid, volume, np.nan)


# `_gradient_quadric`'s layouts: which coefficient fills each entry of G = [2A, b] (3 × 4) and its factor, and which
# entry of GᵀG (4 × 4, flattened) gives each coefficient of ‖∇f‖² and its factor
_G_INDEX = np.array([0, 3, 4, 6, 3, 1, 5, 7, 4, 5, 2, 8])
_G_SCALE = np.array([2.0, 1, 1, 1, 1, 2, 1, 1, 1, 1, 2, 1])
_M_INDEX = np.array([0, 5, 10, 1, 2, 6, 3, 7, 11, 15])
_M_SCALE = np.array([1.0, 1, 1, 2, 2, 2, 2, 2, 2, 1])


def _gradient_quadric(c: np.ndarray) -> np.ndarray:
    """Coefficients of ‖∇f‖² (``[x;1]ᵀ GᵀG [x;1]`` with G = [2A, b])."""
    rows = (c[..., _G_INDEX] * _G_SCALE).reshape(*c.shape[:-1], 3, 4)  # (..., 3, 4) = [2A, b]
    m = np.swapaxes(rows, -1, -2) @ rows  # (..., 4, 4)
    return m.reshape(*c.shape[:-1], 16)[..., _M_INDEX] * _M_SCALE


def _values(design: np.ndarray, c: np.ndarray):
    """f and ‖∇f‖² ``(B, H, N)`` of hypotheses ``c (B, H, 10)`` at the design ``(B, N, 10)`` (one product)."""
    count = c.shape[1]
    values = np.concatenate([c, _gradient_quadric(c)], 1) @ np.ascontiguousarray(np.swapaxes(design, 1, 2))
    return values[:, :count], values[:, count:]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1 + np.tanh(0.5 * x))


def _unit_sphere(shape) -> np.ndarray:
    sphere = np.zeros(shape)
    sphere[..., :3], sphere[..., -1] = 1.0, -1.0
    return sphere


def _weighted_refit(design: np.ndarray, weights: np.ndarray, ridge: float):
    reduced = design[..., :-1]  # (B, N, 9)
    normal = np.einsum("bln,bnk,bnm->blkm", weights, reduced, reduced, optimize=True)
    trace = np.maximum(np.trace(normal, axis1=-2, axis2=-1), 1e-12)
    normal = normal + (ridge * trace / 9)[..., None, None] * np.eye(9)
    rhs = np.einsum("bln,bnk->blk", weights, reduced)
    solution, ok = _solve(normal, rhs)
    return np.concatenate([solution, -np.ones(solution.shape[:-1] + (1,))], -1), ok


def _solve(matrix: np.ndarray, rhs: np.ndarray):
    """Batched ``matrix x = rhs`` with singular systems flagged (``ok`` False, x = 0) instead of raising."""
    singular = ~np.isfinite(matrix).all((-1, -2))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        singular |= np.abs(np.linalg.det(np.where(singular[..., None, None], np.eye(matrix.shape[-1]), matrix))) == 0
    safe = np.where(singular[..., None, None], np.eye(matrix.shape[-1]), matrix)
    solution = np.linalg.solve(safe, rhs[..., None])[..., 0]
    ok = ~singular & np.isfinite(solution).all(-1)
    return np.where(ok[..., None], solution, 0.0), ok


class SoftRansacNumpy:
    """`SoftRansacEllipsoid` (uniform sampling, inference only) from its settings, as the hybrid's ONNX metadata
    records them: ``num_hypotheses, threshold, beta, alpha, refit_top, refit_iterations, max_axis_ratio,
    max_axis_factor, min_semiaxis, max_semiaxis``."""

    def __init__(self, settings: dict):
        self.settings = dict(settings)
        self.num_hypotheses = int(settings["num_hypotheses"])
        self.alpha = float(settings["alpha"])
        self.beta = settings.get("beta")
        self.refit_top = int(settings["refit_top"])
        self.refit_iterations = int(settings["refit_iterations"])
        self.filters = (
            float(settings["max_axis_ratio"]),
            float(settings["max_axis_factor"]),
            settings.get("min_semiaxis"),
            settings.get("max_semiaxis"),
        )

    def fit(
        self,
        points: np.ndarray,
        mask: np.ndarray,
        weights: np.ndarray,
        threshold: np.ndarray,
        rng: np.random.Generator | None = None,
        subsets: np.ndarray | None = None,
    ) -> SoftFitNumpy:
        """Fit ``points (B, N, 3)`` (metres, ``mask (B, N)``) with per-point ``weights (B, N)`` and a per-cloud
        ``threshold (B,)`` in metres; the minimal samples come from ``rng`` or are given as ``subsets (B, H, 9)``."""
        points = np.asarray(points, dtype=np.float64)
        mask = np.asarray(mask, dtype=bool) & np.isfinite(points).all(-1)
        points = np.where(mask[..., None], points, 0.0)
        num_valid = mask.sum(1)
        centroid = points.sum(1) / np.maximum(num_valid, 1)[:, None]
        centred = (points - centroid[:, None]) * mask[..., None]
        scale = np.sqrt((centred**2).sum((1, 2)) / np.maximum(num_valid, 1))
        scale = np.where(scale > 0, scale, 1.0)
        normalized = centred / scale[:, None, None]
        enough = num_valid >= _SAMPLE
        point_weights = np.asarray(weights, dtype=np.float64) * mask
        if (point_weights.sum(-1) <= 0).any():
            raise ValueError("point weights sum to 0 in some cloud; give every cloud some weight")
        design = _monomials(np.where(mask[..., None], normalized, 1e3))
        if subsets is None:
            subsets = sample_subsets(mask, self.num_hypotheses, rng if rng is not None else np.random.default_rng())
        rows = np.take_along_axis(design[:, None], subsets[..., None], axis=2)  # (B, H, 9, 10)
        solution, ok = _solve(rows[..., :-1], np.ones(rows.shape[:-1]))
        coeffs = np.concatenate([solution, -np.ones(solution.shape[:-1] + (1,))], -1)
        high = np.where(mask[..., None], normalized, -np.inf).max(1)
        low = np.where(mask[..., None], normalized, np.inf).min(1)
        spread = (high - low).max(-1)
        spread = np.where(np.isfinite(spread), spread, 0.0)
        valid = ok & _axis_filter(coeffs, spread, scale, *self.filters) & enough[:, None]
        coeffs = np.where(valid[..., None], coeffs, _unit_sphere(coeffs.shape))
        tau = np.asarray(threshold, dtype=np.float64) / scale
        beta = 5.0 / tau if self.beta is None else float(self.beta) * scale
        score = self._score(design, coeffs, tau, beta, point_weights)
        if self.refit_top:
            ranked = np.where(valid, score, -np.inf)
            top = np.argsort(-ranked, axis=1, kind="stable")[:, : min(self.refit_top, self.num_hypotheses)]
            refit = np.take_along_axis(coeffs, top[..., None], axis=1)
            refit_valid = np.isfinite(np.take_along_axis(ranked, top, axis=1))
            for _ in range(self.refit_iterations):
                f, g = _values(design, refit)
                distance = np.sqrt(np.maximum(f**2 / np.maximum(g, _MIN_GRADIENT_SQ), 1e-12))
                soft = _sigmoid(beta[:, None, None] * (tau[:, None, None] - distance))
                refit, refit_ok = _weighted_refit(design, soft * point_weights[:, None] / np.maximum(g, 1e-6), 1e-10)
                refit_valid &= refit_ok & _axis_filter(refit, spread, scale, *self.filters)
                refit = np.where(refit_valid[..., None], refit, _unit_sphere(refit.shape))
            coeffs = np.concatenate([coeffs, refit], 1)
            valid = np.concatenate([valid, refit_valid], 1)
            score = np.concatenate([score, self._score(design, refit, tau, beta, point_weights)], 1)
        found = valid.any(1)
        logit = np.where(valid, self.alpha * score / point_weights.sum(-1, keepdims=True), -np.inf)
        logit = np.where(found[:, None], logit, 0.0)
        logit = logit - logit.max(1, keepdims=True)
        probability = np.exp(logit)
        probability /= probability.sum(1, keepdims=True)
        probability = np.where(valid & found[:, None], probability, 0.0)
        volumes = _volume(np.where(valid[..., None], coeffs, _unit_sphere(coeffs.shape))) * scale[:, None] ** 3
        volumes = np.where(valid, volumes, 0.0)
        expected = (probability * volumes).sum(1)
        variance = (probability * (volumes - expected[:, None]) ** 2).sum(1)
        best = np.take_along_axis(coeffs, probability.argmax(1)[:, None, None], axis=1)  # (B, 1, 10)
        f, g = _values(design, best)
        inliers = (f[:, 0] ** 2 / np.maximum(g[:, 0], _TINY) < tau[:, None] ** 2) & mask
        found_fit = found & _is_ellipsoid(best[:, 0])
        semiaxes = _semiaxes(best[:, 0]) * scale[:, None]
        return SoftFitNumpy(
            volume=expected,
            volume_std=np.sqrt(np.maximum(variance, 1e-30)) * found,
            semiaxes=np.where(found_fit[:, None], semiaxes, np.nan),
            num_inliers=(inliers & found_fit[:, None]).sum(-1),
            found=found_fit,
        )

    @staticmethod
    def _score(design, coeffs, tau, beta, weights) -> np.ndarray:
        f, g = _values(design, coeffs)
        distance = np.abs(f) / np.sqrt(np.maximum(g, _MIN_GRADIENT_SQ))
        return (_sigmoid(beta[:, None, None] * (tau[:, None, None] - distance)) * weights[:, None]).sum(-1)


def _semiaxes(c: np.ndarray) -> np.ndarray:
    """Semi-axes ``(B, 3)`` descending of quadrics ``(B, 10)`` in their own units (NaN where not ellipsoids)."""
    c = _oriented(c)
    a11, a22, a33, d, e, f, g, h, i, j = _columns(c)
    shape = np.stack([np.stack([a11, d / 2, e / 2], -1), np.stack([d / 2, a22, f / 2], -1),
                      np.stack([e / 2, f / 2, a33], -1)], -2)  # fmt: skip
    half = np.stack([g / 2, h / 2, i / 2], -1)
    solution, ok = _solve(shape, half)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = j - (half * solution).sum(-1)  # f at the centre −A⁻¹(b/2)
        eigenvalues = np.linalg.eigvalsh(np.where(ok[:, None, None], shape, np.eye(3)))  # ascending
        semiaxes = np.sqrt(-value[:, None] / eigenvalues)  # descending
    return np.where(ok[:, None], semiaxes, np.nan)

"""The differentiable RANSAC's forward pass in numpy, for the torch-free runtime (no gradients).

`models.soft_ransac.SoftRansacEllipsoid` is the soft fitter; it needs gradients, so it is torch. The robot runs the
hybrid without torch: its ONNX graph predicts the point weights, this forward pass turns them into an ellipsoid,
and the graph's second pass adds the learned correction. Its algebra (solves, invariants, filters, volumes) is the
hard fitter's (`models.fitter.algebra`); what is its own is the soft score, the soft refit and the expectation over
hypotheses. The tests hold it to the torch module on the same minimal samples.

Why not inside the ONNX graph: the graph would need the random subsets as an input, the 9×9 solves as an unrolled
elimination (no batched ``solve`` in ONNX) and the refit's variable-size least squares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from greenhouse_vision.models.fitter.algebra import (
    SAMPLE_SIZE,
    TINY,
    axis_filter,
    columns,
    gradient_quadric,
    is_ellipsoid,
    monomials,
    oriented,
    quadric_volume,
    sample_subsets,
    solve,
)

__all__ = ["SoftFitNumpy", "SoftRansacNumpy"]

_MIN_GRADIENT_SQ = 1e-9


@dataclass
class SoftFitNumpy:
    """Per cloud: ``volume`` (expected, m³), ``volume_std`` (m³), ``semiaxes (B, 3)`` of the most likely
    hypothesis (metres, descending; NaN without a fit), ``num_inliers`` and ``found``."""

    volume: np.ndarray
    volume_std: np.ndarray
    semiaxes: np.ndarray
    num_inliers: np.ndarray
    found: np.ndarray


def _values(design: np.ndarray, c: np.ndarray):
    """f and ‖∇f‖² ``(B, H, N)`` of hypotheses ``c (B, H, 10)`` at the design ``(B, N, 10)`` (one product)."""
    count = c.shape[1]
    values = np.concatenate([c, gradient_quadric(c)], 1) @ np.ascontiguousarray(np.swapaxes(design, 1, 2))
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
    solution, ok = solve(normal, rhs)
    return np.concatenate([solution, -np.ones(solution.shape[:-1] + (1,))], -1), ok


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
        enough = num_valid >= SAMPLE_SIZE
        point_weights = np.asarray(weights, dtype=np.float64) * mask
        if (point_weights.sum(-1) <= 0).any():
            raise ValueError("point weights sum to 0 in some cloud; give every cloud some weight")
        design = monomials(np.where(mask[..., None], normalized, 1e3))
        if subsets is None:
            subsets = sample_subsets(mask, self.num_hypotheses, rng if rng is not None else np.random.default_rng())
        rows = np.take_along_axis(design[:, None], subsets[..., None], axis=2)  # (B, H, 9, 10)
        solution, ok = solve(rows[..., :-1], np.ones(rows.shape[:-1]))
        coeffs = np.concatenate([solution, -np.ones(solution.shape[:-1] + (1,))], -1)
        high = np.where(mask[..., None], normalized, -np.inf).max(1)
        low = np.where(mask[..., None], normalized, np.inf).min(1)
        spread = (high - low).max(-1)
        spread = np.where(np.isfinite(spread), spread, 0.0)
        valid = ok & axis_filter(coeffs, spread, scale, *self.filters) & enough[:, None]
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
                refit_valid &= refit_ok & axis_filter(refit, spread, scale, *self.filters)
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
        volumes = quadric_volume(np.where(valid[..., None], coeffs, _unit_sphere(coeffs.shape))) * scale[:, None] ** 3
        volumes = np.where(valid, volumes, 0.0)
        expected = (probability * volumes).sum(1)
        variance = (probability * (volumes - expected[:, None]) ** 2).sum(1)
        best = np.take_along_axis(coeffs, probability.argmax(1)[:, None, None], axis=1)  # (B, 1, 10)
        f, g = _values(design, best)
        inliers = (f[:, 0] ** 2 / np.maximum(g[:, 0], TINY) < tau[:, None] ** 2) & mask
        found_fit = found & is_ellipsoid(best[:, 0])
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
    c = oriented(c)
    a11, a22, a33, d, e, f, g, h, i, j = columns(c)
    shape = np.stack([np.stack([a11, d / 2, e / 2], -1), np.stack([d / 2, a22, f / 2], -1),
                      np.stack([e / 2, f / 2, a33], -1)], -2)  # fmt: skip
    half = np.stack([g / 2, h / 2, i / 2], -1)
    solution, ok = solve(shape, half)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = j - (half * solution).sum(-1)  # f at the centre −A⁻¹(b/2)
        eigenvalues = np.linalg.eigvalsh(np.where(ok[:, None, None], shape, np.eye(3)))  # ascending
        semiaxes = np.sqrt(-value[:, None] / eigenvalues)  # descending
    return np.where(ok[:, None], semiaxes, np.nan)

"""Residuals and scores of quadric hypotheses on one crop's points (one matrix product each), the refits of the
local optimisation, and the crop's angular window with the extent bound that uses it.

``design (N, 10)`` is the monomials of the crop's normalised points; hypotheses are ``(H, 10)``. ``ray`` is
``(origin, grazing, lateral)`` for the ray-noise residual (the camera at ``origin`` of the normalised frame): the
depth error along each point's ray grows as ``1 + grazing (1/cos θ − 1)`` with the incidence θ, and ``lateral`` is
the error across the ray over the one along it; None: the Sampson distance.
"""

from __future__ import annotations

import math

import numpy as np

from greenhouse_vision.models.fitter.algebra import TINY, fast_solve, gradient_quadric, oriented

MIN_DEPTH = 0.05  # a crop whose 1 % depth quantile is nearer is not in a camera frame
WINDOW_TAIL = 0.01  # the crop's angular window spans its points' 1–99 % range


def values_and_gradients(design: np.ndarray, coeffs: np.ndarray, ray=None) -> tuple[np.ndarray, np.ndarray]:
    """``f`` and ``‖∇f‖²`` ``(H, N)`` of hypotheses ``(H, 10)`` at ``design (N, 10)``, one product; with ``ray``
    (`RansacFitter._ray`) the ray noise's denominator ``‖∇f‖² ((cos θ + g (1 − cos θ))² + λ²) / (1 + λ²)`` instead of
    ``‖∇f‖²``."""
    count = len(coeffs)
    if ray is None:
        values = np.concatenate([coeffs, gradient_quadric(coeffs)]) @ design.T
        return values[:count], values[count:]
    origin, grazing, lateral = ray
    projection, distance = _ray_quadrics(coeffs, origin)
    values = np.concatenate([coeffs, gradient_quadric(coeffs), projection, distance[None]]) @ design.T
    grad_sq, along, distance_sq = values[count : 2 * count], values[2 * count : 3 * count], values[3 * count :]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        cos = np.minimum(np.abs(along) / np.sqrt(np.maximum(grad_sq * distance_sq, TINY)), 1.0)
    normal = cos + grazing * (1 - cos)
    return values[:count], grad_sq * (normal**2 + lateral**2) / (1 + lateral**2)


def _ray_quadrics(coeffs: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ray terms as quadrics in x: ``∇f(x)·(x − o)`` ``(H, 10)`` and ``‖x − o‖²`` ``(10,)``."""
    a11, a22, a33, d, e, f, g, h, i, _ = coeffs.T
    ox, oy, oz = origin
    linear = [
        g - (2 * a11 * ox + d * oy + e * oz),
        h - (d * ox + 2 * a22 * oy + f * oz),
        i - (e * ox + f * oy + 2 * a33 * oz),
    ]
    constant = -(g * ox + h * oy + i * oz)
    projection = np.concatenate([2 * coeffs[:, :6], np.stack([*linear, constant], -1)], -1)
    distance = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, -2 * ox, -2 * oy, -2 * oz, ox * ox + oy * oy + oz * oz])
    return projection, distance


def squared_residuals(design: np.ndarray, coeffs: np.ndarray, residual: str, ray=None) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if residual == "sampson":
            value, grad_sq = values_and_gradients(design, coeffs, ray)
            return value**2 / np.maximum(grad_sq, TINY)
        unit = coeffs / np.maximum(np.linalg.norm(coeffs, axis=-1, keepdims=True), TINY)
        return (unit @ design.T) ** 2


def score_hypotheses(design, coeffs, threshold_sq: float, residual: str, marginal: bool, ray=None, visible=None):
    """Each hypothesis's ``key (H,)`` (higher is better: the marginal score Σ (1 − |r|/τ)², or the inlier count less
    the inliers' mean r²/τ²) and ``count (H,)`` (points with ``|r| < τ``). ``visible (H, N)``: only those points
    support a hypothesis's key (the camera cannot see a solid's back-facing half, `back_facing`); ``count`` counts
    every point (the adaptive stop's inlier ratio)."""
    num_points = len(design)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if residual == "sampson":
            value, grad_sq = values_and_gradients(design, coeffs, ray)
            scaled = np.minimum(value**2 / (grad_sq * threshold_sq), 1.0)
        else:
            unit = coeffs / (np.maximum(np.linalg.norm(coeffs, axis=-1, keepdims=True), TINY) * math.sqrt(threshold_sq))
            scaled = np.minimum((unit @ design.T) ** 2, 1.0)
        count = (num_points - np.floor(scaled).sum(-1)).astype(np.float64)
        if visible is not None:
            scaled = np.where(visible, scaled, 1.0)
        if marginal:
            return ((np.sqrt(scaled) - 1.0) ** 2).sum(-1), count
        total = scaled.sum(-1)
        outliers = np.floor(scaled).sum(-1)
        return (num_points - outliers) - (total - outliers) / num_points, count


def back_facing(design: np.ndarray, coeffs: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """``(H, N)`` bool: the points at which each hypothesis's surface faces away from the camera at ``camera``
    (its outward normal along the ray, ``∇f(p)·(p − o) > 0``): a camera cannot see them there."""
    projection, _ = _ray_quadrics(oriented(coeffs), camera)
    return projection @ design.T > 0


def refit_weights(design, coeffs, threshold_sq: float, residual: str, marginal: bool, ray=None) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        value, grad_sq = values_and_gradients(design, coeffs, ray if residual == "sampson" else None)
        if residual == "sampson":
            residual_sq = value**2 / np.maximum(grad_sq, TINY)
        else:
            residual_sq = (value / np.maximum(np.linalg.norm(coeffs, axis=-1, keepdims=True), TINY)) ** 2
        ratio = residual_sq / threshold_sq
        weight = (1.0 - np.sqrt(np.minimum(ratio, 1.0))) if marginal else (ratio < 1).astype(np.float64)
        typical = (grad_sq * weight).sum(-1, keepdims=True) / np.maximum(weight.sum(-1, keepdims=True), 1)
        return weight / np.maximum(grad_sq, 1e-3 * np.maximum(typical, 1e-12))


def weighted_refit(design: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares with the constant fixed to −1, ``min Σ wᵢ (Dᵢθ − 1)²``, per candidate ``weights (L, N)``:
    ``(L, 10)``, ``ok (L,)``."""
    reduced = design[:, :-1]  # (N, 9)
    weighted = weights[..., None] * reduced  # (L, N, 9)
    normal = np.swapaxes(weighted, 1, 2) @ reduced  # (L, 9, 9)
    solution, ok = fast_solve(normal, weighted.sum(1))
    return np.concatenate([solution, -np.ones((len(solution), 1))], -1), ok


def cloud_spread(normalized: np.ndarray, mask: np.ndarray) -> float:
    if not mask.any():
        return 0.0
    inside = normalized[mask]
    return float((inside.max(0) - inside.min(0)).max())


def crop_window(points: np.ndarray, finite: np.ndarray, tail: float = WINDOW_TAIL) -> np.ndarray:
    """One crop's angular window: its points' ``tail``–``1 − tail`` range of ``x/z`` and
    ``y/z``, ``(2,)``; inf where the crop is not in front of a camera (``tail`` depth quantile within
    `MIN_DEPTH`) or has no finite point."""
    spots = points[finite]
    if not len(spots):
        return np.full(2, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        angles = spots[:, :2] / spots[:, 2:]
        low, high = np.quantile(angles, [tail, 1 - tail], axis=0)
    width = high - low
    if not np.quantile(spots[:, 2], tail) > MIN_DEPTH or not np.isfinite(width).all():
        return np.full(2, np.inf)
    return width


def extent_filter(coeffs: np.ndarray, centroid, scale: float, window: np.ndarray, max_extent: float) -> np.ndarray:
    """The extent bound on one crop's hypotheses ``(H, 10)`` (normalised frame): the
    silhouette, seen from the origin, within ``max_extent`` × ``window``; ``(H,)`` bool. Scalar formulas on
    ``(H,)`` columns (the adjugate's entries written out: no 3×3 arrays for a few dozen hypotheses)."""
    sign = np.where(coeffs[:, :3].sum(-1) < 0, -1.0, 1.0)  # tr A ≥ 0
    a, b, c, d, e, f, g, h, i, j = (coeffs * sign[:, None]).T
    d, e, f, g, h, i = d / 2, e / 2, f / 2, g / 2, h / 2, i / 2  # the symmetric matrix's entries, b/2
    adj_xx, adj_yy, adj_zz = b * c - f * f, a * c - e * e, a * b - d * d
    adj_xy, adj_xz, adj_yz = e * f - d * c, d * f - b * e, d * e - a * f
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        det = a * adj_xx + d * adj_xy + e * adj_xz
        center_x = -(adj_xx * g + adj_xy * h + adj_xz * i) / det
        center_y = -(adj_xy * g + adj_yy * h + adj_yz * i) / det
        center_z = -(adj_xz * g + adj_yz * h + adj_zz * i) / det
        radius_sq = -(j + g * center_x + h * center_y + i * center_z)
        real = (a > 0) & (adj_zz > 0) & (det > 0) & (radius_sq > 0)
        depth = centroid[2] + scale * center_z
        # compared squared: (2·scale·half / depth)² ≤ (max_extent·window)²
        limit = (max_extent * window / (2 * scale)) ** 2
        depth_sq = depth * depth
        inside = (adj_xx * (radius_sq / det) <= limit[0] * depth_sq) & (
            adj_yy * (radius_sq / det) <= limit[1] * depth_sq
        )
    return real & inside & (depth > MIN_DEPTH)


def silhouette_widths(center: np.ndarray, semiaxes: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """`models.ransac.silhouette_widths` for one fit: its angular width and height from the origin, ``(2,)``
    (inf where the centre is within `MIN_DEPTH` or there is no fit)."""
    half = np.sqrt(((rotation * semiaxes) ** 2).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        widths = 2 * half[:2] / center[2]
    if not (center[2] > MIN_DEPTH and np.isfinite(widths).all()):
        return np.full(2, np.inf)
    return widths


def occluded(design: np.ndarray, coeffs: np.ndarray, camera: np.ndarray, margin: float) -> np.ndarray:
    """``(H, N)`` bool: the points each hypothesis's solid contradicts, as a camera at ``camera`` saw them.

    A seen point lies on the camera-facing side of what it belongs to, and nothing solid sits between the camera and
    it. So where the ray from ``camera`` to a point enters a hypothesis's solid more than ``margin`` (the same units
    as the points) before reaching the point, the point is evidence against that solid: a point behind it (a leaf,
    the background, a mixed pixel whose depth lies between the fruit and what is behind it), inside it, or on its
    back-facing half. A point in front of the solid, or on its camera-facing surface within ``margin``, is not.

    With the ray ``x(t) = o + t (p − o)`` (the point at t = 1), ``f(x(t)) = α t² + β t + γ``, where α and β are
    quadrics in p (one matrix product for all hypotheses and points) and γ = f(o). The ray enters the solid at
    t₁ = 2γ / (−β + √(β² − 4αγ)) (the stable root), and the along-ray distance from there to the point is
    ``(1 − t₁) ‖p − o‖``. A solid that holds the camera (γ ≤ 0) contradicts every point."""
    c = oriented(coeffs)  # tr A > 0: f < 0 inside a real ellipsoid
    a11, a22, a33, d, e, f, g, h, i, j = c.T
    ox, oy, oz = camera
    ao = (
        np.stack([2 * a11 * ox + d * oy + e * oz, d * ox + 2 * a22 * oy + f * oz, e * ox + f * oy + 2 * a33 * oz], -1)
        / 2
    )
    o_ao = ao @ camera  # oᵀAo
    gamma = o_ao + c[:, 6:9] @ camera + j  # f(o)
    alpha = np.concatenate([c[:, :6], -2 * ao, o_ao[:, None]], -1)  # (p − o)ᵀA(p − o)
    slope = 2 * ao + c[:, 6:9]  # ∇f(o) = 2Ao + b
    beta = np.concatenate([np.zeros((len(c), 6)), slope, -(slope @ camera)[:, None]], -1)  # ∇f(o)·(p − o)
    distance = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, -2 * ox, -2 * oy, -2 * oz, camera @ camera])
    values = np.concatenate([alpha, beta, distance[None]]) @ design.T
    count = len(c)
    a, b, length = values[:count], values[count : 2 * count], np.sqrt(np.maximum(values[-1], 0.0))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        discriminant = b * b - 4 * a * gamma[:, None]
        entry = 2 * gamma[:, None] / (np.sqrt(np.maximum(discriminant, 0.0)) - b)
        crosses = (a > 0) & (b < 0) & (discriminant > 0) & (entry > 0)
        behind = crosses & ((1 - entry) * length > margin)
    return behind | (gamma <= 0)[:, None]

"""The polish after the search, on one crop's inliers: a robust geometric (Sampson) refinement and the round-fruit
prior on the depth a partial view cannot see.

``points (N, 3)`` are the inliers in their own normalised frame, ``design`` their monomials, quadrics ``(10,)``.
"""

from __future__ import annotations

import math

import numpy as np

from greenhouse_vision.models.fitter.algebra import TINY, fast_solve, lower_median, to_coefficients, to_matrix


def _value_and_gradient(points: np.ndarray, design: np.ndarray, theta: np.ndarray):
    """``f`` ``(N,)`` and ``∇f = 2Ax + b`` ``(N, 3)`` of one quadric at the points."""
    m = to_matrix(theta)
    return design @ theta, 2 * (points @ m[:3, :3] + m[:3, 3])


def _sampson_residual(points: np.ndarray, design: np.ndarray, theta: np.ndarray) -> np.ndarray:
    value, gradient = _value_and_gradient(points, design, theta)
    return value / np.sqrt(np.maximum((gradient**2).sum(-1), TINY))


def _sampson_jacobian(points: np.ndarray, design: np.ndarray, theta: np.ndarray):
    """Sampson residuals ``(N,)`` of one quadric and their Jacobian ``(N, 10)`` in its coefficients."""
    value, gradient = _value_and_gradient(points, design, theta)
    x, y, z = points.T
    gx, gy, gz = gradient.T
    q = np.stack([2 * x * gx, 2 * y * gy, 2 * z * gz, x * gy + y * gx, x * gz + z * gx, y * gz + z * gy,
                  gx, gy, gz, np.zeros_like(gx)], -1)  # fmt: skip
    grad_sq = np.maximum((gradient**2).sum(-1), TINY)
    norm = np.sqrt(grad_sq)
    return value / norm, (design - (value / grad_sq)[:, None] * q) / norm[:, None]


def _geman_mcclure_weights(residual: np.ndarray, c_sq: float) -> np.ndarray:
    """The Geman–McClure loss's IRLS weights ``c⁴ / (r² + c²)²`` (``c_sq`` = c²)."""
    return c_sq**2 / (residual**2 + c_sq) ** 2


def geometric_refine(points, design, start, scale_sq: float, iterations: int = 6):
    """Minimise ``Σ r²/(r² + c²)`` of the Sampson distance r over the points (Levenberg–Marquardt on the IRLS
    normal equations, the constant held at −1), from ``start``; ``c² = scale_sq``. Returns ``(10,)`` and ``ok``
    (False where the start has no constant or there are fewer points than coefficients)."""
    if abs(start[-1]) <= np.finfo(np.float64).eps or len(points) < len(start):
        return start, False
    theta = -start / start[-1]
    c_sq = max(float(scale_sq), TINY)

    def loss(residual):
        r_sq = residual**2
        with np.errstate(invalid="ignore", over="ignore"):
            value = float(np.nan_to_num(r_sq / (r_sq + c_sq), nan=np.inf).sum())
        return value

    residual, jacobian = _sampson_jacobian(points, design, theta)
    current, damping = loss(residual), 1e-3
    for _ in range(iterations):
        weights = _geman_mcclure_weights(residual, c_sq)
        jac = jacobian[:, :-1]
        weighted = jac * weights[:, None]
        normal = weighted.T @ jac
        rhs = (weighted * residual[:, None]).sum(0)
        level = max(float(np.diagonal(normal).mean()), TINY)
        solution, solved = fast_solve((normal + damping * level * np.eye(9))[None], -rhs[None])
        step = np.concatenate([solution[0], [0.0]])
        trial = theta + step
        trial_loss = loss(_sampson_residual(points, design, trial))
        if not (bool(solved[0]) and math.isfinite(trial_loss) and trial_loss < current):
            damping *= 4
            if np.abs(step).max() <= 1e-12 * np.abs(theta).max():
                break
            continue
        theta, current, damping = trial, trial_loss, damping / 3
        residual, jacobian = _sampson_jacobian(points, design, theta)
    return theta, True


def roundness_shrink(points, design, theta, view, prior: float, noise: float) -> tuple[float, bool]:
    """The round-fruit prior: ``log s``, the stretch along ``view`` that takes the fit's view shape g = log(depth
    through the centre / the silhouette's mean radius) to its posterior mean under a N(0, ``prior``²) prior and
    the fit's own uncertainty of g (Gauss–Newton covariance of the points, all the fit's inliers, × ``noise``²);
    and ``ok``."""
    if abs(theta[-1]) <= np.finfo(np.float64).eps or len(points) <= len(theta):
        return 0.0, False
    theta = -theta / theta[-1]
    residual, jacobian = _sampson_jacobian(points, design, theta)
    c_sq = max((2 * 1.4826 * lower_median(np.abs(residual))) ** 2, TINY)
    weights = _geman_mcclure_weights(residual, c_sq)
    jac = jacobian[:, :-1]
    normal = (jac * weights[:, None]).T @ jac
    variance = float((weights * residual**2).sum()) / max(float(weights.sum()) - 9, 1.0)
    quadratic = to_matrix(theta)[:3, :3]
    along = float(view @ quadratic @ view)
    sign, logdet = np.linalg.slogdet(quadratic)
    if not (sign > 0 and along > 0):
        return 0.0, False
    g = 0.25 * logdet - 0.75 * math.log(along)
    try:
        slope = 0.25 * np.linalg.inv(quadratic) - 0.75 * np.outer(view, view) / along
        gradient = np.concatenate([np.diagonal(slope), slope[[0, 0, 1], [1, 2, 2]], np.zeros(3)])
        spread_sq = noise**2 * variance * float(gradient @ np.linalg.solve(normal, gradient))
    except np.linalg.LinAlgError:
        return 0.0, False
    if not (math.isfinite(spread_sq) and spread_sq >= 0):
        return 0.0, False
    weight = prior**2 / (prior**2 + spread_sq)
    return -(1 - weight) * g, True


def scale_along(theta: np.ndarray, view: np.ndarray, log_scale: float) -> np.ndarray:
    """One quadric stretched by ``exp(log_scale)`` along ``view`` about
    its near surface; unit norm."""
    matrix = to_matrix(theta)
    quadratic, half = matrix[:3, :3], matrix[:3, 3]
    center = -np.linalg.solve(quadratic, half)
    depth_sq = -(matrix[3, 3] + half @ center)
    chord = math.sqrt(max(depth_sq / float(view @ quadratic @ view), 0.0))
    pivot = center - chord * view
    inverse = np.eye(3) + (math.exp(-log_scale) - 1) * np.outer(view, view)
    back = np.zeros((4, 4))
    back[:3, :3] = inverse
    back[:3, 3] = (np.eye(3) - inverse) @ pivot
    back[3, 3] = 1.0
    out = to_coefficients(back.T @ matrix @ back)
    return out / np.linalg.norm(out)

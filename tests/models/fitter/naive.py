"""Literal references the fitters' operations are held to: one hypothesis (or one crop) at a time, written as the
formulas read, with eigen-decompositions and solves where the fast code uses closed forms.

They are test code (as pytorch3d keeps its naive twins in its tests): torch, so that the torch operations of the
differentiable fitter and the numpy ones of the hard fitter are held to the same reference.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from greenhouse_vision.models.fitter.scoring import MIN_DEPTH
from greenhouse_vision.models.ops.quadric import (
    coefficients_to_matrix,
    dim_from_coefficients,
    gradient_norm_quadric,
    monomials,
)


class RayNoise(NamedTuple):
    """A depth camera's noise for the residuals: along each point's ray from the camera, growing at grazing angles.

    ``origin (B, d)``: the camera centre in the frame of the design's points (``−centroid / scale`` in the
    normalised frame, zeros in the camera's own); ``use (B,)``: the clouds in a camera frame (the others keep the
    Sampson distance); ``grazing`` g: the ray error grows as ``1 + g (1/cos θ − 1)`` with the incidence θ (1: its
    component along the normal is the same everywhere, and the residual is the Sampson distance); ``lateral`` λ:
    the error across the ray over the one along it. The residual is the Mahalanobis distance to first order,
    ``r² = f² (1 + λ²) / (‖∇f‖² ((cos θ + g (1 − cos θ))² + λ²))``: the Sampson distance where the ray meets the
    surface head on, larger where it grazes it (a small step of the surface there is a long step along the ray).
    """

    origin: Tensor
    use: Tensor
    grazing: float
    lateral: float


def _points_of(design: Tensor) -> tuple[Tensor, int]:
    """The points back from their monomials ``[x², ..., xy, ..., x, ..., 1]`` (the linear columns)."""
    num_coeffs = design.shape[-1]
    dim = 3 if num_coeffs == 10 else 2
    return design[..., num_coeffs - 1 - dim : num_coeffs - 1], dim


def _sampson_sq_naive(coefficients: Tensor, points: Tensor, dim: int) -> Tensor:
    """f²/‖∇f‖² of one quadric at ``points (N, d)``, with ∇f from the symmetric matrix form."""
    matrix = coefficients_to_matrix(coefficients)
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)
    value = ((homogeneous @ matrix) * homogeneous).sum(1)
    gradient = 2 * homogeneous @ matrix[:, :dim]
    return value.square() / gradient.square().sum(1).clamp_min(torch.finfo(points.dtype).tiny)


def _ray_sq_naive(coefficients: Tensor, points: Tensor, origin: Tensor, grazing: float, lateral: float) -> Tensor:
    """`RayNoise`'s residual of one quadric at ``points (N, 3)`` as written: the unit ray ``u`` from ``origin``,
    ``cos θ = |∇f·u| / ‖∇f‖``, ``r² = f² (1 + λ²) / (‖∇f‖² ((cos θ + g (1 − cos θ))² + λ²))``."""
    matrix = coefficients_to_matrix(coefficients)
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)
    value = ((homogeneous @ matrix) * homogeneous).sum(1)
    gradient = 2 * homogeneous @ matrix[:, :3]
    ray = torch.nn.functional.normalize(points - origin, dim=1)
    grad_norm = gradient.norm(dim=1)
    cos = ((gradient * ray).sum(1).abs() / grad_norm).clamp_max(1.0)
    normal = cos + grazing * (1 - cos)
    return value.square() * (1 + lateral**2) / (grad_norm.square() * (normal.square() + lateral**2))


def squared_residuals_naive(design: Tensor, coefficients: Tensor, residual: str, ray: RayNoise | None = None) -> Tensor:
    """`squared_residuals` one hypothesis at a time, from the points and the quadric's matrix."""
    points, dim = _points_of(design)
    out = torch.empty(coefficients.shape[:2] + design.shape[1:2], dtype=design.dtype)
    for b in range(coefficients.shape[0]):
        for h in range(coefficients.shape[1]):
            theta = coefficients[b, h].to(design.dtype)
            if residual == "sampson" and ray is not None and bool(ray.use[b]):
                out[b, h] = _ray_sq_naive(theta, points[b], ray.origin[b].to(design.dtype), ray.grazing, ray.lateral)
            elif residual == "sampson":
                out[b, h] = _sampson_sq_naive(theta, points[b], dim)
            else:
                out[b, h] = (design[b] @ (theta / theta.norm())).square()
    return out


def score_hypotheses_naive(
    design: Tensor,
    coefficients: Tensor,
    threshold_sq: Tensor,
    residual: str,
    marginal: bool = False,
    ray: RayNoise | None = None,
) -> tuple[Tensor, Tensor]:
    """`score_hypotheses` as written in the thesis: count the inliers, break ties by their residual sum
    (``marginal``: Σ over the inliers of (1 − |r|/τ)²)."""
    residual_sq = squared_residuals_naive(design, coefficients, residual, ray)
    keys = torch.empty(coefficients.shape[:2], dtype=torch.float64)
    counts = torch.empty(coefficients.shape[:2], dtype=torch.long)
    num_points = design.shape[1]
    for b in range(coefficients.shape[0]):
        for h in range(coefficients.shape[1]):
            ratio = residual_sq[b, h] / threshold_sq[b]
            inliers = ratio < 1
            counts[b, h] = int(inliers.sum())
            keys[b, h] = float(inliers.sum()) - float(ratio[inliers].sum()) / num_points
            if marginal:
                keys[b, h] = float(((1 - ratio[inliers].sqrt()) ** 2).sum())
    return keys, counts


def axis_filter_naive(
    coefficients: Tensor,
    spread: Tensor,
    scale: Tensor,
    max_axis_ratio: float,
    max_axis_factor: float,
    min_semiaxis: float | None,
    max_semiaxis: float | None,
) -> Tensor:
    """`axis_filter` one hypothesis at a time: centre by a solve, semi-axes from an eigen-decomposition."""
    dim = dim_from_coefficients(coefficients)
    valid = torch.zeros(coefficients.shape[:2], dtype=torch.bool)
    for b in range(coefficients.shape[0]):
        for h in range(coefficients.shape[1]):
            theta = coefficients[b, h].double()
            matrix = coefficients_to_matrix(theta / theta.norm())
            if torch.trace(matrix[:dim, :dim]) < 0:
                matrix = -matrix
            shape = matrix[:dim, :dim]
            eigenvalues = torch.linalg.eigvalsh(shape)
            if eigenvalues[0] <= 1e-12 * eigenvalues[-1].abs().clamp_min(1e-300):
                continue
            center = -torch.linalg.solve(shape, matrix[:dim, dim])
            radius_sq = -(matrix[dim, dim] + matrix[:dim, dim] @ center)
            if radius_sq <= 0:
                continue
            semiaxes = (radius_sq / eigenvalues).sqrt()  # descending (eigenvalues ascending)
            largest, smallest = float(semiaxes[0]), float(semiaxes[-1])
            ok = largest <= max_axis_ratio * smallest and largest <= max_axis_factor * float(spread[b])
            ok = ok and (min_semiaxis is None or smallest * float(scale[b]) >= min_semiaxis)
            ok = ok and (max_semiaxis is None or largest * float(scale[b]) <= max_semiaxis)
            valid[b, h] = ok
    return valid


def extent_filter_naive(
    coefficients: Tensor, centroid: Tensor, scale: Tensor, window: Tensor, max_extent: float
) -> Tensor:
    """`extent_filter` one hypothesis at a time: centre by a solve, the silhouette's half-widths from the
    semi-axes and axes of an eigen-decomposition (``√Σₖ (aₖ Rᵢₖ)²``), in metres."""
    valid = torch.zeros(coefficients.shape[:2], dtype=torch.bool)
    for b in range(coefficients.shape[0]):
        if torch.isinf(window[b]).any():
            valid[b] = True
            continue
        for h in range(coefficients.shape[1]):
            matrix = coefficients_to_matrix(coefficients[b, h].double())
            if torch.trace(matrix[:3, :3]) < 0:
                matrix = -matrix
            eigenvalues, axes = torch.linalg.eigh(matrix[:3, :3])
            if eigenvalues[0] <= 0:
                continue
            center = -torch.linalg.solve(matrix[:3, :3], matrix[:3, 3])
            radius_sq = -(matrix[3, 3] + matrix[:3, 3] @ center)
            if radius_sq <= 0:
                continue
            semiaxes = float(scale[b]) * (radius_sq / eigenvalues).sqrt()
            metric = centroid[b].double() + float(scale[b]) * center
            if metric[2] <= MIN_DEPTH:
                continue
            half = ((axes * semiaxes).square().sum(-1)).sqrt()  # (3,): the silhouette's half-extent per axis
            widths = 2 * half[:2] / metric[2]
            valid[b, h] = bool((widths <= max_extent * window[b]).all())
    return valid


def weighted_refit_naive(design: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """`weighted_refit` (no ridge) as one weighted least-squares problem per candidate (`torch.linalg.lstsq`)."""
    reduced = design[..., :-1].double()
    out = torch.zeros(weights.shape[:2] + design.shape[-1:], dtype=torch.float64)
    ok = torch.zeros(weights.shape[:2], dtype=torch.bool)
    for b in range(weights.shape[0]):
        for candidate in range(weights.shape[1]):
            root = weights[b, candidate].double().clamp_min(0).sqrt().unsqueeze(-1)
            solution = torch.linalg.lstsq(root * reduced[b], root[:, 0], driver="gelsd").solution
            if torch.isfinite(solution).all():
                out[b, candidate] = torch.cat([solution, solution.new_tensor([-1.0])])
                ok[b, candidate] = True
    return out, ok


def sampson_weights(design: Tensor, coefficients: Tensor, inliers: Tensor) -> Tensor:
    """``inlier / ‖∇f(x)‖²``: weights that make the algebraic refit approximate a geometric fit (the reference for
    the fitter's `refit_weights`, which fuses this with the residuals in one product)."""
    grad_sq = gradient_norm_quadric(coefficients.to(design.dtype)) @ design.transpose(1, 2)  # (B, L, N)
    weight = inliers.to(design.dtype)
    typical = (grad_sq * weight).sum(-1, keepdim=True) / weight.sum(-1, keepdim=True).clamp_min(1)
    return weight / torch.maximum(grad_sq, 1e-3 * typical.clamp_min(1e-12))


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
            matrix = _matrix_np(coefficients, dim)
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
        matrix = _matrix_np(best["coefficients"], dim)
        center = -np.linalg.solve(matrix[:dim, :dim], matrix[:dim, dim])
        result["center"] = centroid + scale * center
        result["semiaxes"] = scale * _naive_semiaxes(best["coefficients"], dim)
    return result


def _matrix_np(coefficients: np.ndarray, dim: int) -> np.ndarray:
    """`models.ops.coefficients_to_matrix` on a numpy vector, for the naive reference."""
    return coefficients_to_matrix(torch.from_numpy(np.asarray(coefficients, dtype=np.float64))).numpy()


def _naive_is_ellipsoid(coefficients: np.ndarray, dim: int) -> bool:
    unit = coefficients / np.linalg.norm(coefficients)
    matrix = _matrix_np(unit, dim)
    shape = matrix[:dim, :dim]
    i1, i3, i4 = np.trace(shape), np.linalg.det(shape), np.linalg.det(matrix)
    if dim == 2:
        return i3 > 1e-10 and i1 * i4 < -1e-10
    i2 = sum(np.linalg.det(shape[np.ix_([a, b], [a, b])]) for a, b in ((0, 1), (0, 2), (1, 2)))
    return i2 > 1e-10 and i1 * i3 > 1e-10 and i4 < -1e-10


def _naive_semiaxes(coefficients: np.ndarray, dim: int):
    matrix = _matrix_np(coefficients, dim)
    if np.trace(matrix[:dim, :dim]) < 0:
        matrix = -matrix
    shape = matrix[:dim, :dim]
    center = -np.linalg.solve(shape, matrix[:dim, dim])
    radius_sq = -(matrix[dim, dim] + matrix[:dim, dim] @ center)
    eigenvalues = np.linalg.eigvalsh(shape)
    if radius_sq <= 0 or eigenvalues[0] <= 0:
        return None
    return np.sqrt(radius_sq / eigenvalues)  # descending, eigenvalues ascending


def central_component_naive(points: np.ndarray, mask=None, radius_factor: float = 3.0, central_fraction: float = 0.5,
                            neighbours: int = 12) -> np.ndarray:  # fmt: skip
    """`models.fitter.central_components`' first component of one crop ``(N, 3)`` by breadth-first search over the
    same links (each point to those of its ``neighbours`` nearest within the link radius, both ways)."""
    from greenhouse_vision.models.fitter.segment import _link_radius_sq, _pick

    points = np.asarray(points, dtype=np.float64)
    valid = np.ones(len(points), bool) if mask is None else np.asarray(mask, bool).copy()
    valid &= np.isfinite(points).all(-1)
    count = len(points)
    d2, radius_sq = _link_radius_sq(points, valid, radius_factor)
    k = min(neighbours, count - 1) if count > 1 else 0
    adjacency = {i: set() for i in range(count)}
    for i in range(count):
        if not valid[i] or not k:
            continue
        for j in np.argsort(d2[i], kind="stable")[:k]:
            if d2[i, j] <= radius_sq:
                adjacency[i].add(int(j))
                adjacency[int(j)].add(i)
    labels = np.arange(count)
    seen = set()
    for start in range(count):
        if start in seen or not valid[start]:
            continue
        queue, members = [start], []
        seen.add(start)
        while queue:
            node = queue.pop()
            members.append(node)
            for other in adjacency[node] - seen:
                seen.add(other)
                queue.append(other)
        labels[members] = min(members)
    return _pick(labels, valid, points, central_fraction, 1)[0]

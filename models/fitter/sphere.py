"""A reference ball of known diameter fit as a sphere: the capture's depth-scale error from it (numpy only).

Orchard and greenhouse captures often carry a ball of known diameter. A depth camera whose range reads k× long (a
stereo baseline or focal calibration off, a time-of-flight phase offset near 1 m) moves every point k× further
along its ray from the optical centre: a scaling about the camera centre, which maps a sphere of radius r to one of
radius k·r. The fitted diameter over the known one is therefore the capture's scale, and each fruit volume in it is
k³ too large.

`fit_sphere` is a RANSAC over four-point spheres scored with what the camera can see, as the ellipsoid fitter's
free-space evidence: a seen point lies on the camera-facing half of the surface that produced it, and nothing lies
behind the ball's front surface inside its silhouette (the ball would hide it). A point within ``threshold`` of the
sphere on its front half counts for it; a point beyond its front surface along its own ray counts against it. The
mixed pixels at the rim of a time-of-flight crop, which lie between the ball and what is behind it, then argue
against the larger spheres that would explain them; the outer pixel and a half of each sphere's silhouette (the
crop's own pixel pitch), where a footprint straddles the ball and what lies behind it, counts neither way (its
mixed depth would pull the fit smaller). The winner is refined by least squares on its inliers' along-ray
residuals (a depth camera's error lies along the ray), the threshold read from the crop's own spread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SphereFit", "describe_scale", "fit_sphere", "reference_report", "scale_summary", "sphere_through"]

MIN_POINTS = 9
HYPOTHESES = 400


@dataclass
class SphereFit:
    """``found``; ``center`` (3,) and ``radius`` in metres; ``diameter_mm``; ``scale``: the fitted diameter over the
    known one (None without one); ``inliers``: front-facing points within the final threshold; ``rms_mm``: their
    distance to the sphere; ``reason`` when nothing was found."""

    found: bool
    center: np.ndarray | None = None
    radius: float = math.nan
    scale: float | None = None
    inliers: int = 0
    rms_mm: float = math.nan
    reason: str | None = None

    @property
    def diameter_mm(self) -> float:
        return 2000.0 * self.radius

    def to_dict(self) -> dict:
        return {
            "found": self.found,
            "diameter_mm": self.diameter_mm if self.found else None,
            "scale": self.scale,
            "inliers": self.inliers,
            "rms_mm": self.rms_mm if self.found else None,
            "reason": self.reason,
        }


def sphere_through(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(H, 3)`` and radii ``(H,)`` of the spheres through each ``(H, 4, 3)`` sample (NaN where the four
    points are near coplanar): ``|p|² + D·p + G = 0`` solved per sample."""
    samples = np.asarray(samples, dtype=np.float64)
    a = np.concatenate([samples, np.ones(samples.shape[:2] + (1,))], -1)  # (H, 4, 4)
    b = -(samples**2).sum(-1)  # (H, 4)
    det = np.linalg.det(a)
    scale = np.abs(samples - samples.mean(1, keepdims=True)).max((1, 2)) + 1e-12
    good = np.abs(det) > 1e-6 * scale**3
    solution = np.full(b.shape, np.nan)
    if good.any():
        solution[good] = np.linalg.solve(a[good], b[good][..., None])[..., 0]
    center = -solution[:, :3] / 2
    with np.errstate(invalid="ignore"):
        radius = np.sqrt((center**2).sum(-1) - solution[:, 3])
    return center, radius


def _pixel_pitch(rays: np.ndarray) -> float:
    """The crop's angular pixel pitch (radians): the median angle from a ray to its nearest other ray, on a subset."""
    subset = rays[:: max(1, len(rays) // 200)][:200]
    cosines = np.clip(subset @ rays.T, -1.0, 1.0)
    cosines[cosines > 1.0 - 1e-15] = -1.0  # each ray itself (and exact duplicates)
    return float(np.median(np.arccos(cosines.max(1))))


def _ray_residuals(rays, ranges, center, radius):
    """``(H, N)`` each point's range minus its ray's first crossing of each sphere (range noise lies along the
    ray, so this is the residual a depth camera's error makes); where the ray misses the sphere, its closest
    approach's distance to the surface instead, with ``hit`` False."""
    b = rays @ center.T  # (N, H): u·c
    discriminant = b.T**2 - ((center**2).sum(-1) - radius**2)[:, None]
    hit = discriminant >= 0
    front = b.T - np.sqrt(np.maximum(discriminant, 0.0))
    closest = np.sqrt(np.maximum(((center**2).sum(-1))[:, None] - b.T**2, 0.0)) - radius[:, None]
    return np.where(hit, ranges[None] - front, closest), hit


def _evidence(rays, ranges, center, radius, threshold, margin, rim=0.0):
    """Per hypothesis ``(H, N)``: points within ``threshold`` of its front surface along their ray (support) and
    points more than ``margin`` behind it, inside its silhouette (contradiction: the ball would hide them); neither
    within ``rim`` radians of its edge, where a pixel's footprint straddles the ball and what lies behind it (its
    mixed depth says nothing of the ball's size, and pulls a fit of it smaller)."""
    residual, hit = _ray_residuals(rays, ranges, center, radius)
    if rim > 0:
        norm = np.linalg.norm(center, axis=-1)
        edge = np.arcsin(np.clip(radius / np.maximum(norm, 1e-12), 0.0, 1.0))  # the silhouette's angular radius
        angle = np.arccos(np.clip(rays @ (center / np.maximum(norm, 1e-12)[:, None]).T, -1.0, 1.0)).T  # (H, N)
        hit = hit & (angle < edge[:, None] - rim)
    return hit & (np.abs(residual) < threshold), hit & (residual > margin), residual


def _refine(rays, ranges, center, radius, iterations: int = 15):
    """Gauss-Newton on the along-ray residuals (`_ray_residuals`), numeric Jacobian over (centre, radius)."""
    params = np.array([*center, radius], dtype=np.float64)

    def residuals(x):
        return _ray_residuals(rays, ranges, x[None, :3], x[3:4])[0][0]

    for _ in range(iterations):
        current = residuals(params)
        step_size = 1e-6
        jacobian = np.stack([(residuals(params + step_size * np.eye(4)[k]) - current) / step_size for k in range(4)], 1)
        step, *_ = np.linalg.lstsq(jacobian, -current, rcond=None)
        params = params + step
        if np.abs(step).max() < 1e-7:
            break
    return params[:3], float(params[3])


def fit_sphere(
    points: np.ndarray,
    diameter: float | None = None,
    seed: int = 0,
    threshold: float | None = None,
    hypotheses: int = HYPOTHESES,
) -> SphereFit:
    """A sphere for the crop ``points`` (``(N, 3)`` metres, camera frame; NaN rows dropped).

    Args:
        diameter: the ball's known diameter in metres: hypotheses are kept within 0.5–2× it and ``scale`` is the
            fitted diameter over it (the capture's depth scale). None: radii of 5 mm–0.3 m, no scale.
        threshold: the inlier distance in metres (default 4 mm per metre of the crop's median range, ≥ 2 mm:
            wide enough for a D435 or a time-of-flight camera at its typical noise); refined from the inliers.
    """
    points = np.asarray(points, dtype=np.float64)
    points = points[np.isfinite(points).all(1)]
    if len(points) < MIN_POINTS:
        return SphereFit(False, reason=f"{len(points)} valid points, fewer than {MIN_POINTS}")
    ranges = np.linalg.norm(points, axis=1)
    if (ranges < 1e-6).any():
        points, ranges = points[ranges >= 1e-6], ranges[ranges >= 1e-6]
    rays = points / ranges[:, None]
    guess = max(0.002, 0.004 * float(np.median(ranges))) if threshold is None else threshold
    low, high = (0.25 * diameter, 1.0 * diameter) if diameter else (0.005, 0.3)
    rng = np.random.default_rng(seed)
    samples = points[np.stack([rng.choice(len(points), 4, replace=False) for _ in range(hypotheses)])]
    center, radius = sphere_through(samples)
    keep = np.isfinite(radius) & (radius >= low) & (radius <= high)
    if not keep.any():
        return SphereFit(False, reason="no four points of the crop span a sphere of a plausible size")
    center, radius = center[keep], radius[keep]
    # the crop's own noise: the spread about the best sphere at a generous threshold (truncated at 2 guesses)
    rim = 1.5 * _pixel_pitch(rays)  # a pixel and a half: the band where footprints straddle the ball's edge
    support, hidden, residual = _evidence(rays, ranges, center, radius, 2 * guess, 3 * guess, rim)
    best = int(np.argmax(support.sum(1) - hidden.sum(1)))
    if threshold is None:
        near = residual[best][support[best]]
        noise = 1.4826 * float(np.median(np.abs(near))) if len(near) >= MIN_POINTS else guess / 2
        threshold = max(2.5 * noise, 0.0005)
    margin = 1.2 * threshold  # a seen point this far behind the front surface: the ball would have hidden it
    support, hidden, _ = _evidence(rays, ranges, center, radius, threshold, margin, rim)
    best = int(np.argmax(support.sum(1) - hidden.sum(1)))
    center, radius = center[best], float(radius[best])
    inliers = support[best]
    for _ in range(2):  # refine on the front-facing inliers, then take them again about the refined sphere
        if inliers.sum() < MIN_POINTS:
            break
        center, radius = _refine(rays[inliers], ranges[inliers], center, radius)
        inliers = _evidence(rays, ranges, center[None], np.array([radius]), threshold, margin, rim)[0][0]
    if inliers.sum() < MIN_POINTS or not (low <= radius <= high) or not math.isfinite(radius):
        return SphereFit(False, reason="no sphere of a plausible size explains the crop's camera-facing points")
    residual = _ray_residuals(rays[inliers], ranges[inliers], center[None], np.array([radius]))[0][0]
    return SphereFit(
        True,
        center=center,
        radius=radius,
        scale=(2 * radius / diameter) if diameter else None,
        inliers=int(inliers.sum()),
        rms_mm=1000.0 * float(np.sqrt(np.mean(residual**2))),
    )


def scale_summary(scales) -> dict | None:
    """The capture's depth scale from its reference balls' ``scale`` values (None or NaN: a ball without a fit):
    ``scale`` (their median), ``scale_error`` (``scale − 1``), ``volume_factor`` (``scale³``: how much every
    volume in the capture reads too large), ``spread`` (the scales' range) and ``balls`` / ``found``; None when no
    ball was fit."""
    values = np.array([s for s in scales if s is not None and math.isfinite(s)], dtype=np.float64)
    total = sum(1 for _ in scales)
    if not len(values):
        return None
    scale = float(np.median(values))
    return {
        "scale": scale,
        "scale_error": scale - 1.0,
        "volume_factor": scale**3,
        "spread": [float(values.min()), float(values.max())],
        "balls": total,
        "found": int(len(values)),
    }


def describe_scale(summary: dict | None) -> str:
    """One line for a person: the capture's depth scale from its balls, or that none was fit."""
    if summary is None:
        return "reference balls: none could be fit as a sphere (no depth-scale check)"
    low, high = summary["spread"]
    return (
        f"reference balls: {summary['found']} of {summary['balls']} fit; the capture's depth reads "
        f"{summary['scale_error'] * 100:+.1f} % (ball scales {low:.3f}–{high:.3f}), so its volumes read "
        f"×{summary['volume_factor']:.3f}: check the camera's depth calibration if this is beyond a few per cent"
    )


def reference_report(balls) -> dict:
    """The reference-ball crops (objects with ``points``, ``reference_diameter`` in metres and optionally ``path``,
    ``object_id``, ``frame_id``) fit one by one (crop ``i`` with seed ``i``): ``balls`` (a row each: known and
    fitted diameter, scale, inliers, reason), ``summary`` (`scale_summary`) and ``markdown`` (a table and the
    capture's scale in a sentence)."""
    rows = []
    lines = ["| reference ball | frame | points | known mm | fitted mm | scale |", "|---|---|---|---|---|---|"]
    for index, crop in enumerate(balls):
        fit = fit_sphere(crop.points, crop.reference_diameter, seed=index)
        name = getattr(crop, "path", None) or getattr(crop, "object_id", None) or f"#{index}"
        frame = getattr(crop, "frame_id", None)
        row = {"file": name, "frame_id": frame, "diameter_mm": crop.reference_diameter * 1000, **fit.to_dict()}
        rows.append(row)
        fitted = f"{fit.diameter_mm:.1f} | {fit.scale:.3f}" if fit.found else f"– | – ({fit.reason})"
        lines.append(f"| {name} | {frame or ''} | {len(crop.points)} | {row['diameter_mm']:.1f} | {fitted} |")
    summary = scale_summary([r["scale"] for r in rows])
    return {"balls": rows, "summary": summary, "markdown": "\n".join(lines) + "\n\n" + describe_scale(summary)}

"""The hard fitter's polish of a found fit, on the crop's inliers: the robust geometric refinement and the
round-fruit prior on the depth a single view cannot see (the methods of `RansacFitter` that run after the search;
the mathematics is `models.fitter.refine`). Each step keeps the fit as it was where it found nothing or its answer
fails the fitter's filters."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from greenhouse_vision.models.fitter.algebra import (
    SAMPLE_SIZE,
    is_ellipsoid,
    lower_median,
    metric_quadric,
    monomials,
    to_coefficients,
    to_matrix,
)
from greenhouse_vision.models.fitter.refine import geometric_refine, roundness_shrink, scale_along
from greenhouse_vision.models.fitter.result import Fit, ellipsoid_fit
from greenhouse_vision.models.fitter.scoring import cloud_spread, crop_window, squared_residuals
from greenhouse_vision.models.fitter.segment import even_subset

# The geometric refinement of a crop with more inliers uses an even subset of this many.
GEOMETRIC_POINTS = 2048


class _Frame(NamedTuple):
    """What the filters and the score need to know about the crop in its normalised frame: the cloud's spread and
    scale (metres per unit), its centroid (metres), the angular window (or None), the ray-noise terms (or None) and
    the free-space evidence ``(design, camera)`` of every finite point of the crop (or None)."""

    spread: np.ndarray
    scale: np.ndarray
    centroid: np.ndarray
    window: np.ndarray | None
    ray: tuple | None
    evidence: tuple | None = None


class Polish:
    """`RansacFitter`'s steps after the search (it provides the filters and settings they use)."""

    def _polish(self, fit: Fit, points: np.ndarray, finite: np.ndarray, window) -> Fit:
        """The robust geometric refinement on the crop's inliers where ``geometric`` is
        set, then the round-fruit prior along the line of sight where ``roundness`` is, on the same inlier frame;
        at each step the fit stays as it was where it found nothing or the new one fails a filter."""
        geometric = self.geometric and self.residual == "sampson"
        if not (fit.found and (geometric or self.roundness is not None)):
            return fit
        frame = self._inlier_frame(fit, points, finite)
        if frame is None:
            return fit
        quadric = frame[2]
        if geometric:
            fit, quadric = self._geometric(fit, frame, window)
        if self.roundness is not None:
            fit = self._round(fit, points, finite, window, frame, quadric)
        return fit

    def _inlier_frame(self, fit: Fit, points: np.ndarray, finite: np.ndarray):
        """The fit's inliers within τ (all the crop's, not only the component it was fitted on; an even subset of
        `GEOMETRIC_POINTS` in a larger crop) in their own normalised frame: ``(normalized, design, start, centroid,
        scale)`` with ``start`` the fit's quadric there, or None
        where there are too few inliers."""
        use = fit.inliers & finite
        if int(use.sum()) > GEOMETRIC_POINTS:
            use = even_subset(use, GEOMETRIC_POINTS)
        chosen = points[use]
        count = len(chosen)
        if count < SAMPLE_SIZE:
            return None
        centroid = chosen.sum(0) / count
        scale = math.sqrt(float(((chosen - centroid) ** 2).sum()) / count)
        scale = scale if scale > 0 else 1.0
        normalized = (chosen - centroid) / scale
        transform = np.zeros((4, 4))
        transform[:3, :3] = np.eye(3) * scale
        transform[:3, 3] = centroid
        transform[3, 3] = 1.0
        metric = to_matrix(metric_quadric(fit.center, fit.semiaxes, fit.rotation))
        start = to_coefficients(transform.T @ metric @ transform)
        return normalized, monomials(normalized), start, centroid, scale

    def _accept(self, fit: Fit, coeffs: np.ndarray, normalized, centroid, scale: float, window):
        """``(fit, taken)``: the ellipsoid of ``coeffs`` (the inliers' normalised frame) where it passes the fitter's
        filters, else ``fit`` as it was."""
        count = len(normalized)
        context = _Frame(
            np.array([cloud_spread(normalized, np.ones(count, bool))]), np.array([scale]), centroid, window, None
        )
        if not self._filter(coeffs[None], context)[0]:
            return fit, False
        other = ellipsoid_fit(coeffs, centroid, scale, fit.inliers, bool(is_ellipsoid(coeffs)))
        if not (other.found and self._plausible(other.semiaxes) and self._inside(other, window)):
            return fit, False
        other.num_hypotheses, other.num_valid_hypotheses = fit.num_hypotheses, fit.num_valid_hypotheses
        other.num_dropped_points, other.extra = fit.num_dropped_points, fit.extra
        return other, True

    def _geometric(self, fit: Fit, frame, window) -> tuple[Fit, np.ndarray]:
        """`geometric_refine` on the `_inlier_frame` at c = 2σ̂ (σ̂ = 1.4826 × their median Sampson |r|); the fit
        keeps its ellipsoid unless the refined one passes the same filters. Returns the fit and its quadric in the
        frame."""
        normalized, design, start, centroid, scale = frame
        residual = np.sqrt(squared_residuals(design, start[None], "sampson")[0])
        sigma = 1.4826 * lower_median(residual)
        refined, ok = geometric_refine(normalized, design, start, (2 * sigma) ** 2)
        if not ok:
            return fit, start
        fit, taken = self._accept(fit, refined, normalized, centroid, scale, window)
        return fit, refined if taken else start

    def _round(self, fit: Fit, points: np.ndarray, finite: np.ndarray, window, frame, quadric) -> Fit:
        """`roundness_shrink` of the fit (``quadric`` in the `_inlier_frame`), applied by `scale_along`, for a crop
        in a camera frame (the camera at the origin); the fit keeps its ellipsoid unless the drawn one passes the
        filters."""
        distance = float(np.linalg.norm(fit.center))
        in_camera = window is not None or bool(np.isfinite(crop_window(points, finite)).all())  # window: finite
        if not (fit.found and distance > 0 and in_camera):
            return fit
        normalized, design, _, centroid, scale = frame
        view = fit.center / distance
        log_scale, ok = roundness_shrink(normalized, design, quadric, view, self.roundness, self.roundness_noise)
        if not ok:
            return fit
        drawn = scale_along(quadric, view, log_scale)
        return self._accept(fit, drawn, normalized, centroid, scale, window)[0]

    # ---- one component ------------------------------------------------------------------------------------

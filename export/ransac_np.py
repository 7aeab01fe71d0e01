"""The classical RANSAC fitter in numpy, for the torch-free runtime: `models.ransac.RansacEllipsoid`'s forward pass.

The robot runs the ``ensemble`` (fitter + regressor, weighted by their calibrated errors) without torch: the
regressor is an ONNX graph, the fitter is this file. It is a line-for-line port of the torch fitter with its
defaults (the crop's central component, marginal scoring, the fruit's size prior, LO-RANSAC with the adaptive
stop, the final refit and the rescaled LO) in float64, one crop at a time: a crop's fit depends on its own points
and seed only, as ``RansacEllipsoid(seeds=...)`` promises. The tests hold it to the torch fitter on the same
minimal samples (`tests/export/test_ransac_np.py`), setting by setting. Where each piece comes from:

| numpy (here)                    | torch                                                               |
|---------------------------------|---------------------------------------------------------------------|
| `central_components`            | `models.ops.segment.central_components` (float32 distances as there) |
| `even_subset`                   | `models.ops.sampling.even_subset`                                   |
| `RansacNumpy._fit`              | `RansacEllipsoid._fit` (`prepare_points`, `far_design`, ...)        |
| `RansacNumpy._search`           | `RansacEllipsoid._search` (the chunked loop and its adaptive stop)  |
| `_score`                        | `models.ops.hypotheses.score_hypotheses`                            |
| `_refit_weights`                | `models.ops.hypotheses.refit_weights`                               |
| `_ellipsoid`                    | `models.ellipsoid.fit_from_normalized` / `quadric_to_ellipsoid`      |
| the filters, solves, invariants | `export.soft_ransac_np` (shared with the soft fitter's port)         |

Its random minimal samples come from numpy's generator, so a crop's fit is not the torch fitter's bit for bit
(another draw of the same algorithm); `docs/results.md` compares the two on the realistic sets.
"""

from __future__ import annotations

import copy
import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from greenhouse_vision.export.soft_ransac_np import (
    _axis_filter,
    _gradient_quadric,
    _is_ellipsoid,
    _monomials,
    _oriented,
    _solve,
    _volume,
    sample_subsets,
)

__all__ = [
    "DEFAULTS",
    "FIT_STATUS",
    "FRUIT_SEMIAXES",
    "FitNumpy",
    "RansacNumpy",
    "central_components",
    "crop_seed",
    "crop_window",
    "even_subset",
    "silhouette_widths",
]

_SAMPLE = 9
_TINY = np.finfo(np.float64).tiny
EXPLAINED_WITHIN = 2.0  # models.ransac.EXPLAINED_WITHIN
RESCALE_FLOOR = 0.0005  # models.ransac.RESCALE_FLOOR
# models.ellipsoid.FIT_STATUS (a test holds the two equal): why nothing was found, by status code
FIT_STATUS = (
    "found",
    "too few valid points",
    "no ellipsoid passes the shape and size filters",
    "the best ellipsoid explains too little of the fruit's points",
)
STATUS_FOUND, STATUS_TOO_FEW, STATUS_NO_ELLIPSOID, STATUS_UNEXPLAINED = range(len(FIT_STATUS))

# models.ransac.RESTART_STRIDE (a test holds the two equal)
RESTART_STRIDE = 0x9E3779B97F4A7C15 >> 2

# models.ransac.FRUIT_SEMIAXES (a test holds the two equal)
FRUIT_SEMIAXES = {
    "any": (0.006, 0.08),
    "tomato": (0.006, 0.07),
    "tangerine": (0.012, 0.05),
    "apple": (0.015, 0.06),
}

# RansacEllipsoid's keyword defaults (a test holds them equal); chunk_elements bounds memory here too.
DEFAULTS = {
    "num_hypotheses": 1000,
    "threshold": 0.003,
    "residual": "sampson",
    "max_axis_ratio": 2.0,
    "max_axis_factor": 5.0,
    "min_semiaxis": None,
    "max_semiaxis": None,
    "confidence": 0.999,
    "local_optimization": True,
    "lo_candidates": 4,
    "lo_iterations": 3,
    "refit": True,
    "chunk_elements": 1 << 23,
    "dim": 3,
    "segment": True,
    "scoring": "marginal",
    "depth_noise": 0.0,
    "fruit": "any",
    "min_explained": 0.3,
    "relaxed_axis_ratio": 2.5,
    "segment_candidates": 3,
    "score_points": 512,
    "rescale": 2.0,
    "restarts": 1,
    "max_crop_extent": 1.3,
    "rescale_window": 3.0,
    "grazing": 1.0,
    "lateral_noise": 0.5,
    "geometric": True,
    "roundness": 0.1,
    "roundness_noise": 3.0,
}
MIN_DEPTH = 0.05  # models.ops.hypotheses.MIN_DEPTH
GEOMETRIC_POINTS = 2048  # models.ransac.GEOMETRIC_POINTS
WINDOW_TAIL = 0.01  # models.ops.hypotheses.WINDOW_TAIL

# hypotheses per chunk at most: the adaptive stop usually comes after a few dozen, and numpy gains nothing from
# solving the other 900 (the stop, and so the fit, are the same whatever the chunking)
_CHUNK = 128


@dataclass
class FitNumpy:
    """One crop's fit, as `models.ellipsoid.EllipsoidFit` for one cloud: metres and m³, NaN where not found;
    ``inliers`` over the crop's points (``(N,)``), ``status`` one of the ``STATUS_*`` codes."""

    found: bool
    volume: float
    center: np.ndarray
    semiaxes: np.ndarray
    rotation: np.ndarray
    inliers: np.ndarray
    status: int
    num_hypotheses: int = 0
    num_valid_hypotheses: int = 0
    num_dropped_points: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def reason(self) -> str | None:
        """Why nothing was found (None when it was)."""
        return None if self.found else FIT_STATUS[self.status]


def crop_seed(points: np.ndarray, seed: int = 0) -> int:
    """`trainers.evaluation.crop_seed`: ``seed`` mixed with a checksum of the crop's float32 points."""
    points = np.ascontiguousarray(np.asarray(points, dtype=np.float32))
    return (zlib.crc32(points.tobytes()) + 1_000_003 * int(seed)) % (2**63 - 1)


class RansacNumpy:
    """`RansacEllipsoid` (ellipsoids, inference) in numpy, with the same keyword arguments and defaults.

    Example::

        fit = RansacNumpy().fit(crop)            # crop (N, 3) metres; fit.volume in m³
        fits = RansacNumpy(fruit="tomato").fit_many(crops, seed=0)
    """

    def __init__(self, **settings):
        unknown = sorted(set(settings) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"unknown RANSAC settings {unknown}; valid: {sorted(DEFAULTS)}")
        merged = {**DEFAULTS, **settings}
        if merged["dim"] != 3:
            raise ValueError("the numpy fitter fits ellipsoids only (dim=3)")
        if merged["residual"] not in ("sampson", "algebraic"):
            raise ValueError(f"residual must be 'sampson' or 'algebraic', got {merged['residual']!r}")
        if merged["scoring"] not in ("marginal", "count"):
            raise ValueError(f"scoring must be 'marginal' or 'count', got {merged['scoring']!r}")
        if merged["fruit"] is not None and merged["fruit"] not in FRUIT_SEMIAXES:
            raise ValueError(f"fruit must be one of {sorted(FRUIT_SEMIAXES)} or None, got {merged['fruit']!r}")
        for name in ("num_hypotheses", "restarts"):
            if not isinstance(merged[name], int) or isinstance(merged[name], bool) or merged[name] < 1:
                raise ValueError(f"{name} must be a positive integer, got {merged[name]!r}")
        window = merged["rescale_window"]
        if not isinstance(window, (int, float)) or isinstance(window, bool) or not math.isfinite(window) or window < 1:
            raise ValueError(f"rescale_window must be a number ≥ 1, got {window!r}")
        for name in ("grazing", "lateral_noise"):
            value = merged[name]
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value <= 1:
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        if not isinstance(merged["geometric"], bool):
            raise ValueError(f"geometric must be True or False, got {merged['geometric']!r}")
        for name, allow_none in (("roundness", True), ("roundness_noise", False)):
            value = merged[name]
            if value is None and allow_none:
                continue
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (number and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        self.settings = dict(merged)  # as given (the fruit's bounds below are filled in on the attributes only)
        if merged["fruit"] is not None:
            low, high = FRUIT_SEMIAXES[merged["fruit"]]
            merged["min_semiaxis"] = low if merged["min_semiaxis"] is None else merged["min_semiaxis"]
            merged["max_semiaxis"] = high if merged["max_semiaxis"] is None else merged["max_semiaxis"]
        for name, value in merged.items():
            setattr(self, name, value)
        self.marginal = self.scoring == "marginal"
        self.filters = (float(self.max_axis_ratio), float(self.max_axis_factor), self.min_semiaxis, self.max_semiaxis)
        # where the minimal samples come from: (mask (N,), count, seed) → (count, 9) indices (tests swap it)
        self.sampler = _default_sampler

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.settings.items() if DEFAULTS.get(k) != v}
        return f"RansacNumpy({', '.join(f'{k}={v!r}' for k, v in changed.items())})"

    def fit_many(self, crops, seed: int = 0) -> list[FitNumpy]:
        """One fit per crop ``(N_i, 3)``, each seeded by `crop_seed` (the same crop, the same fit, anywhere)."""
        return [self.fit(crop, crop_seed(crop, seed)) for crop in crops]

    def fit(self, points: np.ndarray, seed: int = 0) -> FitNumpy:
        """Fit one crop: ``points (N, 3)`` metres (non-finite rows are dropped and counted). With ``restarts``
        above 1, the median-volume fit of that many complete fits (the torch fitter's rule: restart r from seed
        ``(seed + r·RESTART_STRIDE) mod 2⁶³``, the lower median of the found ones, restart 0 when none is)."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        finite = np.isfinite(points).all(-1)
        window = crop_window(points, finite) if self.max_crop_extent is not None else None
        window = window if window is not None and np.isfinite(window).all() else None
        components = None
        if self.segment:  # deterministic: once, whatever the restarts
            components = central_components(points, finite, candidates=self.segment_candidates)  # (k, N)
        if self.restarts == 1:
            return self._polish(self._fit_once(points, finite, seed, components, window), points, finite, window)
        fits = [
            self._polish(
                self._fit_once(points, finite, (int(seed) + r * RESTART_STRIDE) % 2**63, components, window),
                points,
                finite,
                window,
            )
            for r in range(self.restarts)
        ]
        found = sorted((f.volume, r) for r, f in enumerate(fits) if f.found)  # ties: the earlier restart
        fit = fits[found[(len(found) - 1) // 2][1]] if found else fits[0]
        fit.num_hypotheses = sum(f.num_hypotheses for f in fits)
        fit.num_valid_hypotheses = sum(f.num_valid_hypotheses for f in fits)
        return fit

    def _fit_once(self, points: np.ndarray, finite: np.ndarray, seed: int, components, window) -> FitNumpy:
        """One complete fit of a crop: the central component, looser, then the next ones (``components``);
        ``window``: the crop's angular window (`crop_window`) for the extent bound, or None."""
        dropped = int((~finite).sum())
        if components is None:
            fit = self._fit(points, finite, seed, window)
            fit.num_dropped_points = dropped
            return fit
        fit = self._fit(points, components[0], seed, window)
        relax = bool(self.relaxed_axis_ratio) and self.relaxed_axis_ratio > self.max_axis_ratio
        if relax and not fit.found and fit.status != STATUS_TOO_FEW:
            relaxed = copy.copy(self)  # the central component once more, looser (as the torch fitter)
            relaxed.max_axis_ratio = self.relaxed_axis_ratio
            relaxed.filters = (float(self.relaxed_axis_ratio), *self.filters[1:])
            other = relaxed._fit(points, components[0], seed, window)
            if other.found:
                fit = other
        for candidate in range(1, len(components)):
            if fit.found or not components[candidate].any() or fit.status == STATUS_TOO_FEW:
                break
            other = self._fit(points, components[candidate], seed, window)
            if other.found:
                fit = other
        fit.num_dropped_points = dropped
        # inliers among all the crop's points, not only the component the fit was made on
        if fit.found:
            design = _monomials(np.where(finite[:, None], points, 0.0))
            metric = _metric_quadric(fit.center, fit.semiaxes, fit.rotation)
            ray = self._ray(points, finite, np.zeros(3))  # the camera frame: the camera at 0
            residual_sq = _squared_residuals(design, metric[None], self.residual, ray)[0]
            tau = self._threshold(points, components[0] & finite)
            fit.inliers = finite & (residual_sq < tau**2)
        else:
            fit.inliers = np.zeros(len(points), bool)
        return fit

    def _polish(self, fit: FitNumpy, points: np.ndarray, finite: np.ndarray, window) -> FitNumpy:
        """`RansacEllipsoid._polish`: the robust geometric refinement on the crop's inliers where ``geometric`` is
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

    def _inlier_frame(self, fit: FitNumpy, points: np.ndarray, finite: np.ndarray):
        """`RansacEllipsoid._inlier_frame` for one crop: ``(normalized, design, start, centroid, scale)``, or None
        where there are too few inliers."""
        use = fit.inliers & finite
        if int(use.sum()) > GEOMETRIC_POINTS:
            use = even_subset(use, GEOMETRIC_POINTS)
        chosen = points[use]
        count = len(chosen)
        if count < _SAMPLE:
            return None
        centroid = chosen.sum(0) / count
        scale = math.sqrt(float(((chosen - centroid) ** 2).sum()) / count)
        scale = scale if scale > 0 else 1.0
        normalized = (chosen - centroid) / scale
        transform = np.zeros((4, 4))
        transform[:3, :3] = np.eye(3) * scale
        transform[:3, 3] = centroid
        transform[3, 3] = 1.0
        metric = _matrix(_metric_quadric(fit.center, fit.semiaxes, fit.rotation))
        start = _coefficients(transform.T @ metric @ transform)
        return normalized, _monomials(normalized), start, centroid, scale

    def _accept(self, fit: FitNumpy, coeffs: np.ndarray, normalized, centroid, scale: float, window):
        """``(fit, taken)``: the ellipsoid of ``coeffs`` (the inliers' normalised frame) where it passes the fitter's
        filters, else ``fit`` as it was."""
        count = len(normalized)
        context = (np.array([_spread(normalized, np.ones(count, bool))]), np.array([scale]), centroid, window, None)
        if not self._filter(coeffs[None], context)[0]:
            return fit, False
        other = _ellipsoid(coeffs, centroid, scale, fit.inliers, bool(_is_ellipsoid(coeffs)))
        if not (other.found and self._plausible(other.semiaxes) and self._inside(other, window)):
            return fit, False
        other.num_hypotheses, other.num_valid_hypotheses = fit.num_hypotheses, fit.num_valid_hypotheses
        other.num_dropped_points, other.extra = fit.num_dropped_points, fit.extra
        return other, True

    def _geometric(self, fit: FitNumpy, frame, window) -> tuple[FitNumpy, np.ndarray]:
        """`RansacEllipsoid._geometric` for one crop: the fit and its quadric in the frame."""
        normalized, design, start, centroid, scale = frame
        residual = np.sqrt(_squared_residuals(design, start[None], "sampson")[0])
        sigma = 1.4826 * _lower_median(residual)
        refined, ok = geometric_refine(normalized, design, start, (2 * sigma) ** 2)
        if not ok:
            return fit, start
        fit, taken = self._accept(fit, refined, normalized, centroid, scale, window)
        return fit, refined if taken else start

    def _round(self, fit: FitNumpy, points: np.ndarray, finite: np.ndarray, window, frame, quadric) -> FitNumpy:
        """`RansacEllipsoid._round` for one crop: only a crop in a camera frame (the camera at the origin)."""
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

    def _threshold(self, points: np.ndarray, mask: np.ndarray) -> float:
        """``threshold + depth_noise · z²`` at the (lower) median depth of the points in ``mask``, metres."""
        if not self.depth_noise:
            return float(self.threshold)
        z = _lower_median(points[mask, 2])
        return float(self.threshold) + self.depth_noise * (0.0 if math.isnan(z) else z) ** 2

    def _fit(self, points: np.ndarray, mask: np.ndarray, seed: int, window: np.ndarray | None = None) -> FitNumpy:
        mask = mask & np.isfinite(points).all(-1)
        num_valid = int(mask.sum())
        clean = np.where(mask[:, None], points, 0.0)
        centroid = clean.sum(0) / max(num_valid, 1)
        centred = (clean - centroid) * mask[:, None]
        scale = math.sqrt(float((centred**2).sum()) / max(num_valid, 1))
        scale = scale if scale > 0 else 1.0
        normalized = centred / scale
        enough = num_valid >= _SAMPLE
        design = _monomials(np.where(mask[:, None], normalized, 1e3))  # (N, 10), padding far away
        threshold_sq = (self._threshold(points, mask) / scale) ** 2
        spread = _spread(normalized, mask)
        subsets = self.sampler(mask, self.num_hypotheses, seed)  # (H, 9)

        scored, scored_valid = design, num_valid
        if self.score_points and num_valid > self.score_points:  # score on an even subset of the points
            thin = even_subset(mask, self.score_points)
            order = np.argsort(~thin, kind="stable")[: self.score_points]
            scored = _monomials(np.where(thin[order, None], normalized[order], 1e3))
            scored_valid = int(thin.sum())
        ray = self._ray(points, mask, -centroid / scale)  # the camera in the normalised frame
        context = (np.array([spread]), np.array([scale]), centroid, window, ray)
        key, coeffs, valid_count, used = self._search(
            design, subsets, scored, scored_valid, threshold_sq, enough, context
        )
        if self.local_optimization:
            key, coeffs = self._optimize(scored, threshold_sq, key, coeffs, self.lo_iterations, context)
        top = int(np.argmax(key))
        key, coeffs = key[top : top + 1], coeffs[top : top + 1]
        if scored is not design:
            rescored, _ = _score(design, coeffs, threshold_sq, self.residual, self.marginal, ray)
            key = np.where(np.isfinite(key), rescored, key)
        if self.refit:
            key, coeffs = self._optimize(design, threshold_sq, key, coeffs, 1, context)
        if self.rescale:
            scale_sq = self._rescaled(design, coeffs, threshold_sq, mask, scale, ray)
            rescored, _ = _score(design, coeffs, scale_sq, self.residual, self.marginal, ray)
            key = np.where(np.isfinite(key), rescored, key)  # a cloud without a hypothesis stays without one
            key, coeffs = self._optimize(design, scale_sq, key, coeffs, self.lo_iterations, context)
        residual_sq = _squared_residuals(design, coeffs, self.residual, ray)[0]
        inliers = (residual_sq < threshold_sq) & mask
        found = bool(np.isfinite(key[0])) and enough and int(inliers.sum()) >= _SAMPLE
        status = STATUS_NO_ELLIPSOID if enough else STATUS_TOO_FEW
        near = (residual_sq < EXPLAINED_WITHIN**2 * threshold_sq) & mask
        explained = int(near.sum()) >= self.min_explained * num_valid
        if self.segment and self.min_explained > 0 and found and not explained:
            status, found = STATUS_UNEXPLAINED, False
        fit = _ellipsoid(coeffs[0], centroid, scale, inliers, found and bool(_is_ellipsoid(coeffs[0])))
        if fit.found and not (self._plausible(fit.semiaxes) and self._inside(fit, window)):
            fit = _ellipsoid(coeffs[0], centroid, scale, inliers, False)
        fit.status = STATUS_FOUND if fit.found else status
        fit.num_hypotheses, fit.num_valid_hypotheses = used, valid_count
        return fit

    def _plausible(self, semiaxes: np.ndarray) -> bool:
        largest, smallest = semiaxes[0], semiaxes[-1]
        ok = bool(np.isfinite(semiaxes).all()) and largest <= 1.01 * self.max_axis_ratio * smallest
        if self.min_semiaxis is not None:
            ok = ok and smallest >= 0.99 * self.min_semiaxis
        if self.max_semiaxis is not None:
            ok = ok and largest <= 1.01 * self.max_semiaxis
        return bool(ok)

    def _inside(self, fit: FitNumpy, window: np.ndarray | None) -> bool:
        """The fitted silhouette within the extent bound, 1 % slack (`RansacEllipsoid._inside`)."""
        if window is None:
            return True
        widths = silhouette_widths(fit.center, fit.semiaxes, fit.rotation)
        return bool((widths <= 1.01 * self.max_crop_extent * window).all())

    def _ray(self, points: np.ndarray, mask: np.ndarray, origin: np.ndarray):
        """``(origin, grazing, lateral)`` for the ray-noise residual (`models.ops.hypotheses.RayNoise`), or None:
        at ``grazing`` 1, or for a crop not in a camera frame (`crop_window`)."""
        if self.grazing >= 1 or not np.isfinite(crop_window(points, mask)).all():
            return None
        return np.asarray(origin, dtype=np.float64), float(self.grazing), float(self.lateral_noise)

    def _rescaled(self, design, coeffs, threshold_sq, mask, scale, ray=None) -> float:
        """``(k·σ̂)²`` within ``[RESCALE_FLOOR, τ]`` (normalised units): σ̂ = 1.4826 × the median |r| of the
        winner's points within τ; where k·σ̂ reaches τ, of those within w·τ and within ``[RESCALE_FLOOR, w·τ]``
        (w = ``rescale_window``)."""
        residual = _squared_residuals(design, coeffs, self.residual, ray)[0]

        def robust_sigma(window_sq: float) -> float:
            sigma = 1.4826 * _lower_median(np.sqrt(residual[mask & (residual < window_sq)]))
            return 0.0 if math.isnan(sigma) else sigma

        sigma, window_sq = robust_sigma(threshold_sq), threshold_sq
        if self.rescale_window > 1 and self.rescale * sigma >= math.sqrt(threshold_sq):
            window_sq = threshold_sq * self.rescale_window**2
            sigma = robust_sigma(window_sq)
        tau = min(max(self.rescale * sigma, RESCALE_FLOOR / scale), math.sqrt(window_sq))
        return tau**2

    def _filter(self, coeffs: np.ndarray, context) -> np.ndarray:
        spread, scale, centroid, window, _ = context
        valid = _axis_filter(coeffs[None], spread, scale, *self.filters)[0]
        if window is not None and valid.any():  # on the few that pass the shape and size filters
            valid[valid] = _extent_filter(coeffs[valid], centroid, float(scale[0]), window, self.max_crop_extent)
        return valid

    def _search(self, design, subsets, scored, scored_valid, threshold_sq, enough, context):
        """Solve, filter and score the minimal samples chunk by chunk until the adaptive stop; the
        ``lo_candidates`` best keys ``(L,)`` and coefficients ``(L, 10)``, the valid and the used counts."""
        best_key = np.full(self.lo_candidates, -np.inf)
        best_coeffs = np.zeros((self.lo_candidates, 10))
        valid_count = used = drawn = 0
        running, done = -np.inf, False
        chunk = max(1, min(self.num_hypotheses, _CHUNK, self.chunk_elements // max(1, len(scored))))
        while drawn < len(subsets) and not done:
            index = subsets[drawn : drawn + chunk]  # (Hc, 9)
            width = len(index)
            rows = design[index]  # (Hc, 9, 10)
            solution, ok = _fast_solve(rows[..., :-1], np.ones(rows.shape[:-1]))
            coeffs = np.concatenate([solution, -np.ones((width, 1))], -1)
            valid = ok & self._filter(coeffs, context) & enough
            key = np.full(width, -np.inf)
            support = key.copy()
            if valid.any():
                value, count = _score(scored, coeffs[valid], threshold_sq, self.residual, self.marginal, context[-1])
                key[valid] = value
                support[valid] = count if self.marginal else value
            use = np.ones(width, bool)
            if self.confidence is not None:
                best_so_far = np.maximum(running, np.maximum.accumulate(support))
                needed = self._required(best_so_far, scored_valid)
                meets = drawn + 1 + np.arange(width) >= needed
                first = int(np.argmax(meets)) if meets.any() else width
                use = np.arange(width) <= first
                done = bool(meets.any())
            key = np.where(use, key, -np.inf)
            running = max(running, float(np.where(use, support, -np.inf).max()))
            valid_count += int((valid & use).sum())
            used += int(use.sum())
            merged_key = np.concatenate([best_key, key])
            top = np.argsort(-merged_key, kind="stable")[: self.lo_candidates]
            best_key, best_coeffs = merged_key[top], np.concatenate([best_coeffs, coeffs])[top]
            drawn += width
        return best_key, best_coeffs, valid_count, used

    def _required(self, best: np.ndarray, num_points: int) -> np.ndarray:
        """``m = ln(1 − P) / ln(1 − w^K)`` per position, infinite while nothing is valid."""
        ratio = np.clip(np.maximum(np.ceil(best), 0) / max(num_points, 1), 0, 1)
        clean = ratio**_SAMPLE
        with np.errstate(divide="ignore"):
            required = math.log(1 - self.confidence) / np.log1p(-np.minimum(clean, 1 - 1e-12))
        return np.where(clean > 0, required, np.inf)

    def _optimize(self, design, threshold_sq, key, coeffs, iterations, context):
        """LO: Sampson-weighted refits on each candidate's inliers, kept where the score does not drop."""
        ray = context[-1]
        for _ in range(iterations):
            weights = _refit_weights(design, coeffs, threshold_sq, self.residual, self.marginal, ray)  # (L, N)
            refit, ok = _refit(design, weights)
            ok = ok & self._filter(refit, context) & np.isfinite(key)
            new_key, _ = _score(design, refit, threshold_sq, self.residual, self.marginal, ray)
            better = ok & (new_key >= key)
            if not better.any():  # nothing moved: every later round would repeat this one exactly
                break
            key = np.where(better, new_key, key)
            coeffs = np.where(better[:, None], refit, coeffs)
        return key, coeffs


# ---- the hypothesis ops (models.ops.hypotheses), one cloud --------------------------------------------------


def _default_sampler(mask: np.ndarray, count: int, seed: int) -> np.ndarray:
    return sample_subsets(mask[None], count, np.random.default_rng(seed))[0]


def _values(design: np.ndarray, coeffs: np.ndarray, ray=None) -> tuple[np.ndarray, np.ndarray]:
    """``f`` and ``‖∇f‖²`` ``(H, N)`` of hypotheses ``(H, 10)`` at ``design (N, 10)``, one product; with ``ray``
    (`RansacNumpy._ray`) the ray noise's denominator instead of ``‖∇f‖²`` (`models.ops.hypotheses.RayNoise`)."""
    count = len(coeffs)
    if ray is None:
        values = np.concatenate([coeffs, _gradient_quadric(coeffs)]) @ design.T
        return values[:count], values[count:]
    origin, grazing, lateral = ray
    projection, distance = _ray_quadrics(coeffs, origin)
    values = np.concatenate([coeffs, _gradient_quadric(coeffs), projection, distance[None]]) @ design.T
    grad_sq, along, distance_sq = values[count : 2 * count], values[2 * count : 3 * count], values[3 * count :]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        cos = np.minimum(np.abs(along) / np.sqrt(np.maximum(grad_sq * distance_sq, _TINY)), 1.0)
    normal = cos + grazing * (1 - cos)
    return values[:count], grad_sq * (normal**2 + lateral**2) / (1 + lateral**2)


def _ray_quadrics(coeffs: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`models.ops.hypotheses._ray_quadrics` for one cloud: ``∇f(x)·(x − o)`` ``(H, 10)`` and ``‖x − o‖²`` ``(10,)``."""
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


def _squared_residuals(design: np.ndarray, coeffs: np.ndarray, residual: str, ray=None) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if residual == "sampson":
            value, grad_sq = _values(design, coeffs, ray)
            return value**2 / np.maximum(grad_sq, _TINY)
        unit = coeffs / np.maximum(np.linalg.norm(coeffs, axis=-1, keepdims=True), _TINY)
        return (unit @ design.T) ** 2


def _score(design, coeffs, threshold_sq: float, residual: str, marginal: bool, ray=None):
    """`score_hypotheses` for one cloud: ``key (H,)`` and ``count (H,)`` (points with ``|r| < τ``)."""
    num_points = len(design)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if residual == "sampson":
            value, grad_sq = _values(design, coeffs, ray)
            scaled = np.minimum(value**2 / (grad_sq * threshold_sq), 1.0)
        else:
            unit = coeffs / (
                np.maximum(np.linalg.norm(coeffs, axis=-1, keepdims=True), _TINY) * math.sqrt(threshold_sq)
            )
            scaled = np.minimum((unit @ design.T) ** 2, 1.0)
        if marginal:
            outliers = (scaled == 1.0).sum(-1)
            key = ((np.sqrt(scaled) - 1.0) ** 2).sum(-1)
            return key, (num_points - outliers).astype(np.float64)
        total = scaled.sum(-1)
        outliers = np.floor(scaled).sum(-1)
        count = num_points - outliers
        return count - (total - outliers) / num_points, count


def _refit_weights(design, coeffs, threshold_sq: float, residual: str, marginal: bool, ray=None) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        value, grad_sq = _values(design, coeffs, ray if residual == "sampson" else None)
        if residual == "sampson":
            residual_sq = value**2 / np.maximum(grad_sq, _TINY)
        else:
            residual_sq = (value / np.maximum(np.linalg.norm(coeffs, axis=-1, keepdims=True), _TINY)) ** 2
        ratio = residual_sq / threshold_sq
        weight = (1.0 - np.sqrt(np.minimum(ratio, 1.0))) if marginal else (ratio < 1).astype(np.float64)
        typical = (grad_sq * weight).sum(-1, keepdims=True) / np.maximum(weight.sum(-1, keepdims=True), 1)
        return weight / np.maximum(grad_sq, 1e-3 * np.maximum(typical, 1e-12))


def _fast_solve(matrix: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`soft_ransac_np._solve` (singular systems: ``ok`` False, x = 0) with one LU for the usual batch that has no
    exactly singular system (numpy then raises, and the slower flagging solve takes over)."""
    if np.isfinite(matrix).all():
        try:
            with np.errstate(invalid="ignore", over="ignore"):
                solution = np.linalg.solve(matrix, rhs[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return _solve(matrix, rhs)
        ok = np.isfinite(solution).all(-1)
        return np.where(ok[..., None], solution, 0.0), ok
    return _solve(matrix, rhs)


def _refit(design: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`models.ops.hypotheses.weighted_refit` (no ridge) of candidates ``weights (L, N)``: ``(L, 10)``, ``ok (L,)``."""
    reduced = design[:, :-1]  # (N, 9)
    weighted = weights[..., None] * reduced  # (L, N, 9)
    normal = np.swapaxes(weighted, 1, 2) @ reduced  # (L, 9, 9)
    solution, ok = _fast_solve(normal, weighted.sum(1))
    return np.concatenate([solution, -np.ones((len(solution), 1))], -1), ok


def _spread(normalized: np.ndarray, mask: np.ndarray) -> float:
    if not mask.any():
        return 0.0
    inside = normalized[mask]
    return float((inside.max(0) - inside.min(0)).max())


def crop_window(points: np.ndarray, finite: np.ndarray, tail: float = WINDOW_TAIL) -> np.ndarray:
    """`models.ops.hypotheses.crop_window` for one crop: its points' ``tail``–``1 − tail`` range of ``x/z`` and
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


def _extent_filter(coeffs: np.ndarray, centroid, scale: float, window: np.ndarray, max_extent: float) -> np.ndarray:
    """`models.ops.hypotheses.extent_filter` for one cloud's hypotheses ``(H, 10)`` (normalised frame): the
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
        # compared squared, as the torch op: (2·scale·half / depth)² ≤ (max_extent·window)²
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


def _lower_median(values: np.ndarray) -> float:
    """torch's median: the lower of the two middle values (NaN for none)."""
    values = np.sort(np.asarray(values, dtype=np.float64)[~np.isnan(values)])
    return float(values[(len(values) - 1) // 2]) if len(values) else math.nan


def _ellipsoid(coeffs: np.ndarray, centroid, scale: float, inliers: np.ndarray, found: bool) -> FitNumpy:
    """`fit_from_normalized` for one cloud: the quadric in the normalised frame → metres (NaN where not found)."""
    nan3 = np.full(3, np.nan)
    if not found:
        return FitNumpy(False, math.nan, nan3, nan3.copy(), np.full((3, 3), np.nan), np.zeros_like(inliers), 0)
    c = _oriented(coeffs)
    a11, a22, a33, d, e, f, g, h, i, j = c
    shape = np.array([[a11, d / 2, e / 2], [d / 2, a22, f / 2], [e / 2, f / 2, a33]])
    half = np.array([g / 2, h / 2, i / 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        center = -np.linalg.solve(shape, half)
        value = j + half @ center
        eigenvalues, eigenvectors = np.linalg.eigh(shape)  # ascending → semi-axes descending
        semiaxes = np.sqrt(-value / eigenvalues)
    if np.linalg.det(eigenvectors) < 0:
        eigenvectors[:, -1] *= -1
    volume = float(_volume(coeffs)) * scale**3
    return FitNumpy(
        found=True,
        volume=volume,
        center=centroid + center * scale,
        semiaxes=semiaxes * scale,
        rotation=eigenvectors,
        inliers=inliers.copy(),
        status=STATUS_FOUND,
    )


def _matrix(c: np.ndarray) -> np.ndarray:
    """`coefficients_to_matrix` for one quadric ``(10,)``: the symmetric form M ``(4, 4)``."""
    a11, a22, a33, d, e, f, g, h, i, j = c
    return np.array([[a11, d / 2, e / 2, g / 2], [d / 2, a22, f / 2, h / 2], [e / 2, f / 2, a33, i / 2],
                     [g / 2, h / 2, i / 2, j]])  # fmt: skip


def _coefficients(m: np.ndarray) -> np.ndarray:
    """`matrix_to_coefficients` for one form ``(4, 4)``."""
    return np.array([m[0, 0], m[1, 1], m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1],
                     m[0, 3] + m[3, 0], m[1, 3] + m[3, 1], m[2, 3] + m[3, 2], m[3, 3]])  # fmt: skip


def _value_and_gradient(points: np.ndarray, design: np.ndarray, theta: np.ndarray):
    """``f`` ``(N,)`` and ``∇f = 2Ax + b`` ``(N, 3)`` of one quadric at the points."""
    m = _matrix(theta)
    return design @ theta, 2 * (points @ m[:3, :3] + m[:3, 3])


def _sampson_residual(points: np.ndarray, design: np.ndarray, theta: np.ndarray) -> np.ndarray:
    value, gradient = _value_and_gradient(points, design, theta)
    return value / np.sqrt(np.maximum((gradient**2).sum(-1), _TINY))


def _sampson_jacobian(points: np.ndarray, design: np.ndarray, theta: np.ndarray):
    """`models.ops.hypotheses._sampson_jacobian` for one cloud: residuals ``(N,)``, Jacobian ``(N, 10)``."""
    value, gradient = _value_and_gradient(points, design, theta)
    x, y, z = points.T
    gx, gy, gz = gradient.T
    q = np.stack([2 * x * gx, 2 * y * gy, 2 * z * gz, x * gy + y * gx, x * gz + z * gx, y * gz + z * gy,
                  gx, gy, gz, np.zeros_like(gx)], -1)  # fmt: skip
    grad_sq = np.maximum((gradient**2).sum(-1), _TINY)
    norm = np.sqrt(grad_sq)
    return value / norm, (design - (value / grad_sq)[:, None] * q) / norm[:, None]


def _geman_mcclure_weights(residual: np.ndarray, c_sq: float) -> np.ndarray:
    """`models.ops.hypotheses._geman_mcclure_weights` for one cloud whose points all count."""
    return c_sq**2 / (residual**2 + c_sq) ** 2


def geometric_refine(points, design, start, scale_sq: float, iterations: int = 6):
    """`models.ops.hypotheses.geometric_refine` for one cloud whose points are all used: ``(10,)``, ``ok``."""
    if abs(start[-1]) <= np.finfo(np.float64).eps or len(points) < len(start):
        return start, False
    theta = -start / start[-1]
    c_sq = max(float(scale_sq), _TINY)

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
        level = max(float(np.diagonal(normal).mean()), _TINY)
        solution, solved = _fast_solve((normal + damping * level * np.eye(9))[None], -rhs[None])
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
    """`models.ops.hypotheses.roundness_shrink` for one cloud whose points are all the fit's inliers: ``log s``
    and ``ok``."""
    if abs(theta[-1]) <= np.finfo(np.float64).eps or len(points) <= len(theta):
        return 0.0, False
    theta = -theta / theta[-1]
    residual, jacobian = _sampson_jacobian(points, design, theta)
    c_sq = max((2 * 1.4826 * _lower_median(np.abs(residual))) ** 2, _TINY)
    weights = _geman_mcclure_weights(residual, c_sq)
    jac = jacobian[:, :-1]
    normal = (jac * weights[:, None]).T @ jac
    variance = float((weights * residual**2).sum()) / max(float(weights.sum()) - 9, 1.0)
    quadratic = _matrix(theta)[:3, :3]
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
    """`models.ops.hypotheses.scale_along` for one quadric: stretched by ``exp(log_scale)`` along ``view`` about
    its near surface; unit norm."""
    matrix = _matrix(theta)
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
    out = _coefficients(back.T @ matrix @ back)
    return out / np.linalg.norm(out)


def _metric_quadric(center, semiaxes, rotation) -> np.ndarray:
    """`ellipsoid_to_quadric` normalised to unit norm: the fit's quadric in metres, ``(10,)``."""
    shape = (rotation / semiaxes**2) @ rotation.T
    half = -shape @ center
    constant = center @ shape @ center - 1
    c = np.array([shape[0, 0], shape[1, 1], shape[2, 2], 2 * shape[0, 1], 2 * shape[0, 2], 2 * shape[1, 2],
                  2 * half[0], 2 * half[1], 2 * half[2], constant])  # fmt: skip
    return c / np.linalg.norm(c)


# ---- segmentation (models.ops.segment) and even subsets (models.ops.sampling), one crop ---------------------


def even_subset(mask: np.ndarray, max_points: int) -> np.ndarray:
    """Every ⌈n / max_points⌉-th valid point, as a mask ``(N,)``."""
    count = int(mask.sum())
    rank = np.cumsum(mask) - 1
    step = max(1, (count + max_points - 1) // max_points)
    return mask & (rank % step == 0)


def _cdist_sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances in float32 the way torch's ``cdist(compute_mode="use_mm_for_euclid_dist")`` has them
    (``|a|² + |b|² − 2ab`` from one product, clamped, rooted and squared again)."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    left = np.concatenate([-2 * a, (a * a).sum(-1, keepdims=True), np.ones((len(a), 1), np.float32)], -1)
    right = np.concatenate([b, np.ones((len(b), 1), np.float32), (b * b).sum(-1, keepdims=True)], -1)
    with np.errstate(invalid="ignore", over="ignore"):
        return np.sqrt(np.maximum(left @ right.T, np.float32(1e-30))) ** 2


def _link_radius_sq(points: np.ndarray, valid: np.ndarray, radius_factor: float):
    """``(N, N)`` squared distances (self and padding effectively infinite) and the link radius²."""
    far = 1e3 * (1 + np.arange(len(points), dtype=np.float32))
    spots = np.where(valid[:, None], np.nan_to_num(points).astype(np.float32), far[:, None])
    d2 = _cdist_sq(spots, spots)
    np.fill_diagonal(d2, np.inf)
    nearest = d2.min(-1) if len(points) else np.zeros(0, np.float32)
    spacing = _lower_median(nearest[valid].astype(np.float64))
    spacing = np.float32(0.0 if math.isnan(spacing) else spacing)
    return d2, float(spacing * np.float32(radius_factor**2))  # float32, as torch has it


def _lateral_window(xy: np.ndarray, valid: np.ndarray, tail: float = 0.05):
    if not valid.any():
        return np.zeros(2), np.zeros(2)
    low, center, high = np.quantile(xy[valid], [tail, 0.5, 1 - tail], axis=0)
    return center, (high - low) / 2


def central_components(
    points: np.ndarray,
    mask: np.ndarray | None = None,
    radius_factor: float = 3.0,
    central_fraction: float = 0.5,
    neighbours: int = 12,
    max_rounds: int = 200,
    max_points: int = 256,
    candidates: int = 1,
) -> np.ndarray:
    """`models.ops.segment.central_components` for one crop ``(N, 3)``: masks ``(candidates, N)`` of the connected
    components with the most points near its lateral centre, most first (all-False rows where it has fewer)."""
    return _central_components(
        points, mask, radius_factor, central_fraction, neighbours, max_rounds, max_points, candidates
    )[0]


def _central_components(
    points, mask, radius_factor, central_fraction, neighbours, max_rounds, max_points, candidates
) -> tuple[np.ndarray, float]:
    """`central_components` and the link radius² it used (so that a subset's caller need not compute it again)."""
    points = np.asarray(points, dtype=np.float64)
    valid = np.ones(len(points), bool) if mask is None else np.asarray(mask, bool).copy()
    valid &= np.isfinite(points).all(-1)
    count = len(points)
    if count > max_points:
        thin = even_subset(valid, max_points)
        order = np.argsort(~thin, kind="stable")[:max_points]
        subset, in_subset = points[order], thin[order]
        kept, radius_sq = _central_components(
            subset, in_subset, radius_factor, central_fraction, neighbours, max_rounds, max_points, candidates
        )
        spots = np.where(in_subset[:, None], np.nan_to_num(subset), 1e6)
        d2 = _cdist_sq(np.nan_to_num(points), spots)
        nearest = d2.argmin(-1)
        close = d2[np.arange(count), nearest] <= radius_sq
        return (valid & close)[None] & kept[:, nearest], radius_sq
    d2, radius_sq = _link_radius_sq(points, valid, radius_factor)
    k = min(neighbours, count - 1) if count > 1 else 1
    if count <= 1:
        index, linked = np.zeros((count, 1), np.int64), np.zeros((count, 1), bool)
    else:
        index = np.argpartition(d2, k - 1, axis=-1)[:, :k]  # the k nearest (their order does not matter)
        linked = (np.take_along_axis(d2, index, -1) <= radius_sq) & valid[:, None]
    flat = np.where(linked, index, np.arange(count)[:, None]).reshape(-1)
    labels = np.arange(count)
    for _ in range(max_rounds):
        pulled = labels[flat].reshape(count, -1).min(-1) if count else labels
        pushed = labels.copy()
        np.minimum.at(pushed, flat, np.repeat(labels, flat.size // max(count, 1)))
        updated = np.minimum(pulled, pushed)
        updated = updated[updated]  # pointer jumping
        if np.array_equal(updated, labels):
            break
        labels = updated
    return _pick(labels, valid, points, central_fraction, candidates), radius_sq


def _pick(labels, valid, points, central_fraction: float, candidates: int) -> np.ndarray:
    count = len(labels)
    sizes = np.bincount(labels, weights=valid, minlength=count).astype(np.int64)
    center, half = _lateral_window(points[:, :2], valid)
    near = valid & (np.abs(np.nan_to_num(points[:, :2]) - center) <= central_fraction * half).all(-1)
    central = np.bincount(labels[near], minlength=count).astype(np.int64)  # central points per label
    score = np.where(central > 0, central * (count + 1) + sizes, 0)  # most central first, then the bigger
    if score.max(initial=0) <= 0:
        score = sizes
    chosen = np.argsort(-score, kind="stable")[: min(candidates, count)]
    masks = valid[None] & (labels[None] == chosen[:, None]) & (score[chosen] > 0)[:, None]
    if len(masks) < candidates:
        masks = np.concatenate([masks, np.zeros((candidates - len(masks), count), bool)])
    return masks

"""Batched RANSAC for ellipsoids (9-point samples) and ellipses (5-point samples).

The classical method of the reference thesis, vectorised: every cloud of a padded batch draws H minimal samples,
solves all of them as one batched linear solve, keeps the real ellipsoids (invariant test) that pass the
semi-axis filters, and scores all surviving hypotheses against all points as one matrix product per chunk.
Local optimisation (LO-RANSAC) refits the best few hypotheses on their inliers. The pieces are the ops of
`models.ops.minimal` and `models.ops.hypotheses`; `ransac_naive` is the literal loop the tests hold it to.
"""

from __future__ import annotations

import copy
import math
from dataclasses import fields, replace

import numpy as np
import torch
from torch import Tensor, nn

from greenhouse_vision.models.ellipsoid import (
    STATUS_FOUND,
    STATUS_NO_ELLIPSOID,
    STATUS_TOO_FEW,
    STATUS_UNEXPLAINED,
    EllipsoidFit,
    PreparedPoints,
    check_points,
    check_positive,
    fit_from_normalized,
    prepare_points,
)
from greenhouse_vision.models.ops import (
    coefficients_to_matrix,
    matrix_to_coefficients,
    monomials,
    num_coefficients,
    sample_subsets,
)
from greenhouse_vision.models.ops.hypotheses import (
    MIN_DEPTH,
    axis_filter,
    cloud_spread,
    crop_window,
    far_design,
    geometric_refine,
    inlier_mask,
    ray_noise,
    refit_weights,
    roundness_shrink,
    scale_along,
    score_hypotheses,
    silhouette_bound,
    squared_residuals,
    weighted_refit,
)
from greenhouse_vision.models.ops.minimal import solve_minimal
from greenhouse_vision.models.ops.sampling import even_subset
from greenhouse_vision.models.ops.segment import central_components
from greenhouse_vision.models.registry import register_model

__all__ = ["CLASSIC", "FRUIT_SEMIAXES", "RESIDUALS", "SCORINGS", "RansacEllipse", "RansacEllipsoid", "ransac_naive"]

RESIDUALS = ("algebraic", "sampson")
SCORINGS = ("count", "marginal")

# The geometric refinement (`geometric=True`) of a crop with more inliers uses an even subset of this many.
GEOMETRIC_POINTS = 2048

# A fit explains the points within this many thresholds of it (the `min_explained` test), and a rescaled threshold
# is never below RESCALE_FLOOR metres.
EXPLAINED_WITHIN = 2.0
RESCALE_FLOOR = 0.0005
# restart r of a crop draws its samples from (seed + r·RESTART_STRIDE) mod 2⁶³: a large odd constant, so that the
# restarts of crops with nearby seeds do not share streams
RESTART_STRIDE = 0x9E3779B97F4A7C15 >> 2
_SEED_MASK = 2**63 - 1
# a stand-in quadric (x² + y² + z² − 1) for the rows a batched step leaves alone
_UNIT_SPHERE = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], dtype=torch.float64)

# The thesis's fitter as written: count scoring at a fixed threshold on every point of the crop, no size prior
# (what `ransac_naive` and the soft fitter's hard limit are tested against; `RansacEllipsoid(**CLASSIC)`).
CLASSIC = {
    "scoring": "count",
    "segment": False,
    "fruit": None,
    "score_points": None,
    "min_explained": 0.0,
    "rescale": None,
    "max_crop_extent": None,
    "geometric": False,
    "roundness": None,
}

# Semi-axis bounds (metres) of the fruit a fitter may return: generous ranges of what is grown, so that a fit never
# reports a 5-litre tomato (cherry tomatoes from ~1 cm radius to beefsteak ~5.5 cm; tangerines 2.5–4 cm radius with a
# flatter polar axis; apples 3–4.5 cm); "any" spans them all.
FRUIT_SEMIAXES = {
    "any": (0.006, 0.08),
    "tomato": (0.006, 0.07),
    "tangerine": (0.012, 0.05),
    "apple": (0.015, 0.06),
}


@register_model("ransac", kind="fitter")
class RansacEllipsoid(nn.Module):
    """Batched RANSAC ellipsoid fitter (LO-RANSAC with adaptive stopping, memory-bounded chunks).

    The defaults need no threshold tuned to the sensor (docs/methods/ransac.md): the marginal score, the crop's
    central component, the fruit's plausible sizes, and a reason (``EllipsoidFit.status``) where nothing fits.
    ``RansacEllipsoid(**CLASSIC)`` is the thesis's fitter.

    Args:
        num_hypotheses: maximum number of minimal samples per cloud (the thesis's "iterations").
        threshold: metres (Sampson distance; for ``residual="algebraic"`` the algebraic distance of unit-norm
            coefficients in the normalised frame, scaled back to metres): with ``scoring="marginal"`` the largest
            noise scale considered, with ``scoring="count"`` the inlier threshold.
        residual: ``"sampson"`` (default) or ``"algebraic"``.
        max_axis_ratio: largest / smallest semi-axis allowed (thesis: 2).
        max_axis_factor: largest semi-axis ≤ factor × the cloud's largest bounding-box side (thesis: 5).
        min_semiaxis, max_semiaxis: metric bounds on the semi-axes, metres (default: the fruit's, see ``fruit``).
        confidence: adaptive stopping probability P in ``m = ln(1-P)/ln(1-w^K)``; None draws all hypotheses.
        local_optimization: refit the best ``lo_candidates`` hypotheses on their inliers ``lo_iterations`` times.
        refit: a final Sampson-weighted least-squares refit on the winner's inliers, kept if it scores no worse.
        chunk_elements: hypotheses × points evaluated at once, bounding memory (≈ 12 bytes each).
        dim: 3 for ellipsoids, 2 for ellipses.
        segment: fit the connected component that fills each crop's centre (`models.ops.segment`), for crops
            straight from a detector box (board, leaves or a neighbour in it); ellipsoids only.
        scoring: ``"marginal"`` (MSAC averaged over a uniform prior on the threshold up to ``threshold``: no
            threshold to tune) or ``"count"`` (the thesis's inlier count at ``threshold``).
        depth_noise: k in m⁻¹: each cloud's threshold becomes ``threshold + k·z²`` at its median depth z.
        fruit: ``"any"``, ``"tomato"``, ``"tangerine"``, ``"apple"`` (semi-axis bounds of `FRUIT_SEMIAXES` where
            ``min_semiaxis`` / ``max_semiaxis`` are not given) or None (no size prior); ellipsoids only.
        min_explained: when segmenting, a fit with fewer than this fraction of its component's points within
            ``EXPLAINED_WITHIN`` thresholds of it is rejected (``status``: explains too little).
        segment_candidates: central components tried per crop, most central first, until one gives a plausible
            fit.
        relaxed_axis_ratio: when segmenting and the most central component gives no fit, it is fitted once more
            with this ``max_axis_ratio`` before the next component is tried (None, or not above max_axis_ratio:
            straight to the next).
        score_points: clouds with more valid points score hypotheses and run LO on an even subset of this many
            (the refit and the inliers use every point); None scores every point.
        rescale: after the search, LO again with the threshold at ``rescale`` × the winner's robust residual
            standard deviation σ̂ (1.4826 × the median |r| of its points within ``threshold``), within
            ``[RESCALE_FLOOR, threshold]``; None skips it.
        rescale_window: where ``rescale`` × σ̂ reaches ``threshold`` (the crop's noise is wider than the threshold
            lets it show: a far crop of a D435), σ̂ is read again from the points within ``rescale_window`` ×
            ``threshold`` and the bound may grow to that; 1: never. A crop whose noise fits the threshold is fitted
            as before; a noisy one is refined at its own noise instead of a bound that cuts it.
        max_crop_extent: an ellipsoid whose silhouette, seen from the camera at the origin, is wider or taller than
            this many times the crop's angular extent (its points' 1–99 % range of x/z and y/z: the box or mask it
            was cut from) is not a hypothesis: a fit that spans the fruit and its neighbour, or a leaf's wide shell,
            is dropped before scoring (not after: the search then finds the fruit). None: no such bound; crops not
            in a camera frame (1 % depth quantile within 5 cm) get none either.
        grazing: the noise model of the residual, for crops in a camera frame: the depth error along each point's
            ray grows as ``1 + grazing · (1/cos θ − 1)`` with the incidence θ (`models.ops.hypotheses.RayNoise`).
            1 (default): its component along the skin's normal is the same everywhere, and the residual is the
            Sampson distance; 0: a depth image whose error does not grow at grazing incidence, so at the
            silhouette it runs along the skin, where the Sampson distance would take it for a deeper shell
            (docs/results.md, "What biases a clean fit"). Which one a camera has is for its own crops to say.
        lateral_noise: the error across a ray over the one along it (λ of `RayNoise`), with ``grazing`` < 1.
        geometric: after the local optimisation, minimise a robust (Geman–McClure) loss of the Sampson distance
            itself over the fit's inliers within τ, at twice their robust σ (`geometric_refine`): the reweighted
            algebraic refits stop at a shrunken ellipsoid on partial noisy views. Ellipsoids, Sampson residual
            only (the numpy twin has the same step); False: the fit as the local optimisation leaves it.
        roundness: for crops in a camera frame, the spread (log units) among fruit of the depth through the
            centre along the line of sight over the silhouette's mean radius (0 for a sphere; 0.1: tomatoes and
            tangerines, `roundness_shrink`). A partial view pins the silhouette but not that depth: after the
            refinement each fit is stretched along its line of sight, about its near surface, to the posterior
            mean of that ratio under this prior and the fit's own uncertainty of it (a precise fit keeps its
            depth, a far noisy one moves towards the silhouette's sphere). None: the fit's own depth.
        roundness_noise: how much larger than the fit's Gauss–Newton covariance (every point an independent
            measurement) the uncertainty of that depth is taken to be: a D4xx's depth carries error along its rays
            that the fit absorbs and no residual shows, and a fruit is no exact ellipsoid. A property of the camera:
            3 (default) for a D4xx, 1 for a depth image with independent per-pixel noise (docs/methods/ransac.md).
        restarts: complete fits per crop (segmentation shared; each from its own seed, ``(seed + r·RESTART_STRIDE)
            mod 2⁶³``, restart 0 being the single fit), answered by the one of the median volume among those that
            found one (the lower median of an even count; restart 0 when none did). On noisy partial views many
            shells score alike and one fit's volume moves by 6–9 % from seed to seed; the median of 3 removes much
            of that, at 1.4–3.6× the time (docs/results.md).
    """

    def __init__(
        self,
        num_hypotheses: int = 1000,
        threshold: float = 0.003,
        residual: str = "sampson",
        max_axis_ratio: float = 2.0,
        max_axis_factor: float = 5.0,
        min_semiaxis: float | None = None,
        max_semiaxis: float | None = None,
        confidence: float | None = 0.999,
        local_optimization: bool = True,
        lo_candidates: int = 4,
        lo_iterations: int = 3,
        refit: bool = True,
        chunk_elements: int = 1 << 23,
        dim: int = 3,
        segment: bool = True,
        scoring: str = "marginal",
        depth_noise: float = 0.0,
        fruit: str | None = "any",
        min_explained: float = 0.3,
        relaxed_axis_ratio: float | None = 2.5,
        segment_candidates: int = 3,
        score_points: int | None = 512,
        rescale: float | None = 2.0,
        restarts: int = 1,
        max_crop_extent: float | None = 1.3,
        rescale_window: float = 3.0,
        grazing: float = 1.0,
        lateral_noise: float = 0.5,
        geometric: bool = True,
        roundness: float | None = 0.1,
        roundness_noise: float = 3.0,
    ):
        super().__init__()
        if not isinstance(num_hypotheses, int) or num_hypotheses < 1:
            raise ValueError(f"num_hypotheses must be a positive integer, got {num_hypotheses!r}")
        check_positive("threshold", threshold)
        if residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {list(RESIDUALS)}, got {residual!r}")
        check_positive("max_axis_ratio", max_axis_ratio)
        check_positive("max_axis_factor", max_axis_factor)
        check_positive("min_semiaxis", min_semiaxis, allow_none=True)
        check_positive("max_semiaxis", max_semiaxis, allow_none=True)
        if confidence is not None and not 0 < confidence < 1:
            raise ValueError(f"confidence must be in (0, 1) or None, got {confidence!r}")
        if not isinstance(lo_candidates, int) or lo_candidates < 1:
            raise ValueError(f"lo_candidates must be a positive integer, got {lo_candidates!r}")
        if not isinstance(chunk_elements, int) or chunk_elements < 1:
            raise ValueError(f"chunk_elements must be a positive integer, got {chunk_elements!r}")
        self.dim = dim
        self.sample_size = num_coefficients(dim) - 1
        self.num_hypotheses = num_hypotheses
        self.threshold = float(threshold)
        self.residual = residual
        self.max_axis_ratio = float(max_axis_ratio)
        self.max_axis_factor = float(max_axis_factor)
        self.min_semiaxis = min_semiaxis
        self.max_semiaxis = max_semiaxis
        self.confidence = confidence
        self.local_optimization = local_optimization
        self.lo_candidates = lo_candidates
        self.lo_iterations = lo_iterations
        self.refit = refit
        self.chunk_elements = chunk_elements
        self.segment = bool(segment)
        if scoring not in SCORINGS:
            raise ValueError(f"scoring must be one of {list(SCORINGS)}, got {scoring!r}")
        self.scoring = scoring
        self.depth_noise = float(depth_noise)
        if fruit is not None and fruit not in FRUIT_SEMIAXES:
            raise ValueError(f"fruit must be one of {sorted(FRUIT_SEMIAXES)} or None, got {fruit!r}")
        self.fruit = fruit if dim == 3 else None
        if self.fruit is not None:  # the fruit's plausible sizes, unless bounds are given
            low, high = FRUIT_SEMIAXES[self.fruit]
            self.min_semiaxis = low if min_semiaxis is None else min_semiaxis
            self.max_semiaxis = high if max_semiaxis is None else max_semiaxis
        if not 0 <= min_explained < 1:
            raise ValueError(f"min_explained must be in [0, 1), got {min_explained!r}")
        self.min_explained = float(min_explained)
        self.relaxed_axis_ratio = None if relaxed_axis_ratio is None else float(relaxed_axis_ratio)
        if not isinstance(segment_candidates, int) or segment_candidates < 1:
            raise ValueError(f"segment_candidates must be a positive integer, got {segment_candidates!r}")
        self.segment_candidates = segment_candidates
        if score_points is not None and (not isinstance(score_points, int) or score_points < 1):
            raise ValueError(f"score_points must be a positive integer or None, got {score_points!r}")
        self.score_points = score_points
        check_positive("rescale", rescale, allow_none=True)
        self.rescale = rescale
        if not isinstance(restarts, int) or isinstance(restarts, bool) or restarts < 1:
            raise ValueError(f"restarts must be a positive integer, got {restarts!r}")
        self.restarts = restarts
        check_positive("max_crop_extent", max_crop_extent, allow_none=True)
        self.max_crop_extent = None if max_crop_extent is None or dim != 3 else float(max_crop_extent)
        if (
            not isinstance(rescale_window, (int, float))
            or isinstance(rescale_window, bool)
            or not math.isfinite(rescale_window)
            or rescale_window < 1
        ):
            raise ValueError(f"rescale_window must be a number ≥ 1, got {rescale_window!r}")
        self.rescale_window = float(rescale_window)
        for name, value in (("grazing", grazing), ("lateral_noise", lateral_noise)):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value <= 1:
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        self.grazing, self.lateral_noise = float(grazing), float(lateral_noise)
        if not isinstance(geometric, bool):
            raise ValueError(f"geometric must be True or False, got {geometric!r}")
        self.geometric = geometric
        check_positive("roundness", roundness, allow_none=True)
        check_positive("roundness_noise", roundness_noise)
        self.roundness = None if roundness is None else float(roundness)
        self.roundness_noise = float(roundness_noise)

    @property
    def marginal(self) -> bool:
        return self.scoring == "marginal"

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, num_hypotheses={self.num_hypotheses}, threshold={self.threshold}, "
            f"residual={self.residual!r}, confidence={self.confidence}, lo={self.local_optimization}"
        )

    def _filter(self, coefficients: Tensor, limits: tuple, prepared: PreparedPoints) -> Tensor:
        """``(B, H)``: the hypotheses within the shape and size bounds and (``limits = (spread, extent)``, extent
        not None: `silhouette_bound`) the extent bound."""
        spread, extent = limits
        bounds = (self.max_axis_ratio, self.max_axis_factor, self.min_semiaxis, self.max_semiaxis)
        return axis_filter(coefficients, spread, prepared.scale, *bounds, extent=extent)

    def _window(self, points: Tensor, mask: Tensor) -> Tensor | None:
        """Each crop's angular window ``(B, 2)`` for the extent bound (None when there is none, or no crop of the
        batch is in a camera frame: nothing to compute per hypothesis)."""
        if self.max_crop_extent is None:
            return None
        window = crop_window(points, mask)
        return window if bool(torch.isfinite(window).all(-1).any()) else None

    def forward(
        self,
        points: Tensor,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
        seeds: Tensor | None = None,
    ):
        """Fit one ellipsoid per cloud.

        Args:
            points: ``(B, N, d)`` metres; NaN/inf points are dropped and counted.
            mask: ``(B, N)`` bool, True for real points (padding is False).
            generator: seeded torch.Generator on the points' device; same seed, same fit.
            seeds: ``(B,)`` int64, one seed per cloud instead of ``generator``: then a cloud's fit depends on its
                own seed and points only, never on the rest of the batch (its samples, its adaptive stop and its
                refinement are its own).

        Returns:
            `EllipsoidFit` with ``status`` (`FIT_STATUS`): ``found=False`` for clouds with fewer than K valid
            points, no ellipsoid that passes the filters, or (segmenting) no fit that explains ``min_explained``
            of its component.
        """
        # inference mode: a fit of one small crop issues thousands of small operators, and inference mode's lighter
        # dispatch (no autograd or version-counter bookkeeping) takes ~11 % off it; the same values as no_grad.
        # The result is cloned outside it, so a caller gets ordinary tensors.
        with torch.inference_mode():
            fit = self._forward(points, mask, generator, seeds)
        return fit.cloned()

    def _forward(self, points, mask, generator, seeds) -> EllipsoidFit:
        segmenting = self.segment and self.dim == 3
        mask = check_points(points, mask, self.dim)
        window = self._window(points, mask)  # the whole crop's, whatever component is fitted
        if self.restarts == 1:
            if not segmenting:
                return self._polish(self._fit(points, mask, generator, seeds, window), points, mask, window)
            components = central_components(points, mask, candidates=self.segment_candidates)  # (B, k, N)
            fit = self._forward_once(points, mask, generator, seeds, components, window)
            return self._polish(fit, points, mask, window)
        count, batch = self.restarts, points.shape[0]
        repeat = lambda tensor: tensor.repeat_interleave(count, 0)  # noqa: E731
        restart_seeds = None
        if seeds is not None:  # restart r from (seed + r·stride) mod 2⁶³ (int64 wraps; the mask keeps the residue)
            offsets = RESTART_STRIDE * torch.arange(count, dtype=torch.long, device=points.device)
            restart_seeds = ((seeds.long().view(-1, 1) + offsets) & _SEED_MASK).flatten()
        if segmenting:  # the segmentation is deterministic: once per crop, whatever the restarts
            components = central_components(points, mask, candidates=self.segment_candidates)
            fits = self._forward_once(
                repeat(points), repeat(mask), generator, restart_seeds, repeat(components), _rows(window, None, count)
            )
        else:
            fits = self._fit(repeat(points), repeat(mask), generator, restart_seeds, _rows(window, None, count))
        fits = self._polish(fits, repeat(points), repeat(mask), _rows(window, None, count))
        volume = torch.where(fits.found, fits.volume.double(), torch.inf).view(batch, count)
        found = fits.found.view(batch, count).sum(1)
        ranked = volume.argsort(dim=1, stable=True)  # found fits by volume, then the rest (restart order)
        median = ranked.gather(1, ((found - 1).clamp_min(0) // 2).view(-1, 1))[:, 0]  # restart 0 if none found
        fit = fits[torch.arange(batch, device=points.device) * count + median]
        fit.num_hypotheses = fits.num_hypotheses.view(batch, count).sum(1)  # every restart's draws
        fit.num_valid_hypotheses = fits.num_valid_hypotheses.view(batch, count).sum(1)
        return fit

    def _forward_once(self, points, mask, generator, seeds, components, window) -> EllipsoidFit:
        """One segmented fit per crop: ``components`` are `central_components`' masks ``(B, k, N)`` (the fruit's
        own points of a crop cut from a detector box, then the next central components where the first is a leaf
        or the board and gives no plausible fruit), ``window`` the crops' angular windows or None."""
        dropped = (mask & ~torch.isfinite(points).all(-1)).sum(1)
        fit = self._fit(points, components[:, 0], generator, seeds, window)
        if self.relaxed_axis_ratio and self.relaxed_axis_ratio > self.max_axis_ratio:
            # a partial, noisy view of an oblate fruit often has no hypothesis within max_axis_ratio, and the next
            # component (a leaf, a neighbour) then answers with a wrong fruit: the central one first, looser
            retry = ~fit.found & (fit.status != STATUS_TOO_FEW)
            if bool(retry.any()):
                rows = retry.nonzero().flatten()
                relaxed = copy.copy(self)  # the same fitter but for the ratio bound (no state to share)
                relaxed.max_axis_ratio = self.relaxed_axis_ratio
                row_seeds = None if seeds is None else seeds[rows]
                other = relaxed._fit(points[rows], components[rows, 0], generator, row_seeds, _rows(window, rows))
                fit = _replace_rows(fit, rows, other, other.found)
        for candidate in range(1, components.shape[1]):
            retry = ~fit.found & components[:, candidate].any(1) & (fit.status != STATUS_TOO_FEW)
            if not bool(retry.any()):
                break
            rows = retry.nonzero().flatten()
            row_seeds = None if seeds is None else seeds[rows]
            other = self._fit(points[rows], components[rows, candidate], generator, row_seeds, _rows(window, rows))
            fit = _replace_rows(fit, rows, other, other.found)
        fit.num_dropped_points = dropped
        # inliers among all the crop's points, not only the component the fit was made on
        valid = mask & torch.isfinite(points).all(-1)
        design = monomials(torch.where(valid.unsqueeze(-1), points, torch.zeros_like(points)).double())
        ray = self._ray(points, valid, torch.zeros_like(points[:, 0]))  # the camera frame: the camera at 0
        coefficients = fit.coefficients.double().nan_to_num(0.0).unsqueeze(1)
        residual_sq = squared_residuals(design, coefficients, self.residual, ray=ray)
        tau = self._thresholds(points, components[:, 0] & valid)
        fit.inliers = valid & fit.found.unsqueeze(-1) & (residual_sq[:, 0] < tau.square().unsqueeze(-1))
        fit.num_inliers = fit.inliers.sum(-1)
        return fit

    def _fit(self, points, mask, generator, seeds, window=None) -> EllipsoidFit:
        """One fit per cloud of the points in ``mask`` (``window``: the crops' angular windows ``(B, 2)`` for the
        extent bound, or None)."""
        prepared = prepare_points(points, mask, self.dim, self.sample_size)
        if self.grazing < 1:  # the camera, at the origin of the crop's frame, in the normalised frame
            origin = -prepared.centroid / prepared.scale.unsqueeze(-1).to(prepared.centroid.dtype)
            prepared = replace(prepared, ray=self._ray(points, prepared.mask, origin))
        design = far_design(prepared.normalized, prepared.mask)  # (B, N, P)
        batch, num_points, num_coeffs = design.shape
        threshold_sq = (self._thresholds(points, prepared.mask) / prepared.scale).square().to(design.dtype)  # (B,)
        spread = cloud_spread(prepared.normalized, prepared.mask)
        subsets = sample_subsets(prepared.mask, self.num_hypotheses, self.sample_size, generator, seeds)  # (B, H, K)

        scored, scored_valid = design, prepared.num_valid
        if self.score_points and int(prepared.num_valid.max()) > self.score_points:
            # large clouds score their hypotheses on an even subset; the best few are re-scored on every point
            thin = even_subset(prepared.mask, self.score_points)
            order = torch.argsort((~thin).to(torch.int8), dim=1, stable=True)[:, : self.score_points]
            picked = prepared.normalized.gather(1, order.unsqueeze(-1).expand(-1, -1, self.dim))
            scored, scored_valid = far_design(picked, thin.gather(1, order)), thin.sum(1)
        extent = (
            None
            if window is None
            else silhouette_bound(prepared.centroid, prepared.scale, window, self.max_crop_extent)
        )
        limits = (spread, extent)
        best_key, best_coeffs, num_valid, used = self._search(
            design, prepared, limits, threshold_sq, subsets, scored, scored_valid
        )
        key, coeffs = best_key, best_coeffs.double()
        if self.local_optimization:  # on the scoring subset too; the final refit below sees every point
            key, coeffs = self._optimize(scored, prepared, limits, threshold_sq, key, coeffs, self.lo_iterations)
        top = key.argmax(1)
        key = key.gather(1, top.view(-1, 1))
        coeffs = coeffs.gather(1, top.view(-1, 1, 1).expand(-1, 1, num_coeffs))  # (B, 1, P)
        if scored is not design:  # the winner's score on every point, for the refit to beat
            rescored, _ = score_hypotheses(
                design, coeffs, threshold_sq, self.residual, marginal=self.marginal, ray=prepared.ray
            )
            key = torch.where(torch.isfinite(key), rescored, key)
        if self.refit:
            key, coeffs = self._optimize(design, prepared, limits, threshold_sq, key, coeffs, 1)
        if self.rescale:  # LO again at the noise scale the winner's own residuals show
            scale_sq = self._rescaled(design, coeffs, threshold_sq, prepared)  # (k·σ̂)², k = rescale
            rescored, _ = score_hypotheses(
                design, coeffs, scale_sq, self.residual, marginal=self.marginal, ray=prepared.ray
            )
            key = torch.where(torch.isfinite(key), rescored, key)  # a cloud without a hypothesis stays without one
            key, coeffs = self._optimize(design, prepared, limits, scale_sq, key, coeffs, self.lo_iterations)
        inliers = inlier_mask(design, coeffs, threshold_sq, self.residual, prepared.ray)[:, 0] & prepared.mask
        found = torch.isfinite(key[:, 0]) & prepared.enough & (inliers.sum(-1) >= self.sample_size)
        status = torch.where(prepared.enough, STATUS_NO_ELLIPSOID, STATUS_TOO_FEW)
        near = inlier_mask(design, coeffs, EXPLAINED_WITHIN**2 * threshold_sq, self.residual, prepared.ray)[:, 0]
        near = near & prepared.mask
        explained = near.sum(-1) >= self.min_explained * prepared.num_valid
        if self.segment and self.min_explained > 0:
            status = torch.where(found & ~explained, STATUS_UNEXPLAINED, status)
            found = found & explained
        # the ellipsoid in float64 whatever the input (a float32 cast of a refit quadric can turn 27 mm into 48 m),
        # then held to the filters once more in metres
        exact = replace(prepared, centroid=prepared.centroid.double(), scale=prepared.scale.double())
        fit = fit_from_normalized(coeffs[:, 0].double(), exact, inliers, found, used, num_valid)
        implausible = fit.found & ~(self._plausible(fit.semiaxes) & self._inside(fit, window))
        if bool(implausible.any()):  # rare: those rows become not found (NaN fields), the rest stay
            fit = fit_from_normalized(coeffs[:, 0].double(), exact, inliers, fit.found & ~implausible, used, num_valid)
        fit.status = torch.where(fit.found, STATUS_FOUND, status).long()
        return fit.to(points.dtype)

    def _plausible(self, semiaxes: Tensor) -> Tensor:
        """``(B,)``: metric semi-axes (descending) within the ratio and size bounds, 1 % slack for the difference
        between the filters' closed forms and the eigen-decomposition."""
        largest, smallest = semiaxes[:, 0], semiaxes[:, -1]
        ok = torch.isfinite(semiaxes).all(-1) & (largest <= 1.01 * self.max_axis_ratio * smallest)
        if self.min_semiaxis is not None:
            ok = ok & (smallest >= 0.99 * self.min_semiaxis)
        if self.max_semiaxis is not None:
            ok = ok & (largest <= 1.01 * self.max_semiaxis)
        return ok

    def _inside(self, fit: EllipsoidFit, window: Tensor | None) -> Tensor:
        """``(B,)``: the fitted silhouette within the extent bound (1 % slack, as `_plausible`); all True without
        a window."""
        if window is None:
            return torch.ones(fit.found.shape, dtype=torch.bool, device=fit.found.device)
        inside = (silhouette_widths(fit) <= 1.01 * self.max_crop_extent * window).all(-1)
        return inside | torch.isinf(window).any(-1)

    def _rescaled(self, design: Tensor, coeffs: Tensor, threshold_sq: Tensor, prepared: PreparedPoints) -> Tensor:
        """``(k·σ̂)²`` per cloud, within ``[RESCALE_FLOOR, τ]``: σ̂ = 1.4826 × the median |r| of the winner's points
        within τ (a robust standard deviation of the noise about it), k = ``rescale``; where k·σ̂ reaches τ, σ̂ of
        the points within w·τ and the bound within ``[RESCALE_FLOOR, w·τ]``, w = ``rescale_window``."""
        residual = squared_residuals(design, coeffs.to(design.dtype), self.residual, ray=prepared.ray)[:, 0]  # (B, N)

        def robust_sigma(window_sq: Tensor) -> Tensor:  # 1.4826 × the median |r| of the points within the window
            near = prepared.mask & (residual < window_sq.unsqueeze(-1).to(residual.dtype))
            return 1.4826 * torch.where(near, residual.sqrt(), torch.nan).nanmedian(1).values.nan_to_num(0.0)

        sigma, window_sq = robust_sigma(threshold_sq), threshold_sq
        wider = self.rescale * sigma >= threshold_sq.sqrt().to(sigma.dtype)
        if self.rescale_window > 1 and bool(wider.any()):  # k·σ̂ reaching τ: the noise is wider than τ shows
            wide_sq = threshold_sq * self.rescale_window**2
            sigma = torch.where(wider, robust_sigma(wide_sq), sigma)  # read again, wider, for those crops
            window_sq = torch.where(wider, wide_sq, threshold_sq)
        low = (RESCALE_FLOOR / prepared.scale).to(sigma.dtype)
        tau = torch.minimum(torch.maximum(self.rescale * sigma, low), window_sq.sqrt().to(sigma.dtype))
        return tau.square().to(threshold_sq.dtype)

    def _polish(self, fit: EllipsoidFit, points: Tensor, mask: Tensor, window: Tensor | None) -> EllipsoidFit:
        """The fit, refined by `_geometric` where ``geometric`` is set (ellipsoids, Sampson residual), then drawn
        towards a round fruit along the line of sight by `_round` where ``roundness`` is set (ellipsoids); both on
        the same `_inlier_frame` (the refinement keeps the fit's inliers)."""
        geometric = self.geometric and self.residual == "sampson"
        if self.dim != 3 or not (geometric or self.roundness is not None):
            return fit
        valid = mask & torch.isfinite(points).all(-1)
        frame = self._inlier_frame(fit, points, valid)
        quadric = frame[3]
        if geometric:
            fit, quadric = self._geometric(fit, frame, window)
        if self.roundness is not None:
            fit = self._round(fit, points, valid, window, frame, quadric)
        return fit

    def _inlier_frame(self, fit: EllipsoidFit, points: Tensor, valid: Tensor):
        """The fit's inliers within τ (``fit.inliers``: all the crop's, not only the component it was fitted on,
        whose rim the segmentation may have trimmed; an even subset of `GEOMETRIC_POINTS` in a larger crop) in
        their own normalised frame: ``(prepared, use, design, start)``, ``start`` the fit's quadric there."""
        use = fit.inliers & valid
        if int(use.sum(1).max()) > GEOMETRIC_POINTS:  # a large crop refines on an even subset of its inliers
            thin = even_subset(use, GEOMETRIC_POINTS)
            order = torch.argsort((~thin).to(torch.int8), dim=1, stable=True)[:, :GEOMETRIC_POINTS]
            points = points.gather(1, order.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
            use = thin.gather(1, order)
        prepared = prepare_points(points, use, 3, self.sample_size)
        scale = prepared.scale.double()
        # the fit's quadric in the inliers' normalised frame: f(centroid + scale·x), M' = Tᵀ M T
        transform = torch.zeros(points.shape[0], 4, 4, dtype=torch.float64, device=points.device)
        transform[:, :3, :3] = torch.eye(3, dtype=torch.float64, device=points.device) * scale.view(-1, 1, 1)
        transform[:, :3, 3] = prepared.centroid.double()
        transform[:, 3, 3] = 1.0
        matrix = coefficients_to_matrix(fit.coefficients.double().nan_to_num(0.0))
        start = matrix_to_coefficients(transform.transpose(1, 2) @ matrix @ transform)
        prepared = replace(prepared, centroid=prepared.centroid.double(), scale=scale)
        return prepared, use, monomials(prepared.normalized.double()), start

    def _accept(self, fit: EllipsoidFit, coefficients: Tensor, ok: Tensor, prepared, use, window):
        """``(fit, taken)``: ``fit`` with the rows where ``ok`` and ``coefficients`` (the inliers' normalised frame)
        pass the fitter's filters replaced by the ellipsoid of ``coefficients`` (``taken (B,)``); the rest as they
        were."""
        extent = None
        if window is not None:
            extent = silhouette_bound(prepared.centroid, prepared.scale, window, self.max_crop_extent)
        limits = (cloud_spread(prepared.normalized, use), extent)
        ok = ok & fit.found & prepared.enough & self._filter(coefficients.unsqueeze(1), limits, prepared)[:, 0]
        if not bool(ok.any()):
            return fit, ok
        counts = (fit.num_hypotheses, fit.num_valid_hypotheses)
        other = fit_from_normalized(coefficients, prepared, fit.inliers, ok, *counts)
        ok = other.found & self._plausible(other.semiaxes) & self._inside(other, window)
        if not bool(ok.any()):
            return fit, ok
        other = other.to(fit.volume.dtype)
        other.status, other.num_dropped_points = fit.status, fit.num_dropped_points
        rows = ok.nonzero().flatten()
        return _replace_rows(fit, rows, other[ok], torch.ones(int(ok.sum()), dtype=torch.bool)), ok

    def _geometric(self, fit: EllipsoidFit, frame, window: Tensor | None) -> tuple[EllipsoidFit, Tensor]:
        """`geometric_refine` of each found fit on its `_inlier_frame` at c = 2σ̂ (σ̂ = 1.4826 × their median
        Sampson |r|); a row keeps its fit unless the refined one passes the same filters. Returns the fit and each
        row's quadric in the frame (the refined one where it was taken)."""
        prepared, use, design, start = frame
        normalized = prepared.normalized.double()
        residual = squared_residuals(design, start.unsqueeze(1), "sampson")[:, 0]
        sigma = 1.4826 * torch.where(use, residual.sqrt(), torch.nan).nanmedian(1).values.nan_to_num(0.0)
        refined, ok = geometric_refine(normalized, design, start, use, (2 * sigma).square())
        fit, taken = self._accept(fit, refined, ok, prepared, use, window)
        return fit, torch.where(taken.unsqueeze(-1), refined, start)

    def _round(self, fit: EllipsoidFit, points: Tensor, valid: Tensor, window, frame, quadric: Tensor) -> EllipsoidFit:
        """`roundness_shrink` of each found fit (``quadric``, in the `_inlier_frame` ``frame``) of a crop in a camera
        frame (the camera at the origin), applied by `scale_along`; a row keeps its fit unless the drawn one passes
        the filters."""
        in_camera = torch.isfinite(window if window is not None else crop_window(points, valid)).all(-1) & fit.found
        if not bool(in_camera.any()):
            return fit
        prepared, use, design, _ = frame
        center = fit.center.double().nan_to_num(0.0)
        distance = center.norm(dim=-1, keepdim=True)
        in_camera = in_camera & (distance.squeeze(-1) > 0)
        view = center / distance.clamp_min(torch.finfo(torch.float64).tiny)
        normalized = prepared.normalized.double()
        log_scale, ok = roundness_shrink(normalized, design, quadric, use, view, self.roundness, self.roundness_noise)
        ok = ok & in_camera
        keep = ok.unsqueeze(-1)  # the other rows get a unit sphere seen along z, whose algebra stays finite
        quadric = torch.where(keep, quadric, _UNIT_SPHERE.to(quadric))
        view = torch.where(keep, view, torch.tensor([0.0, 0.0, 1.0], dtype=view.dtype, device=view.device))
        drawn = scale_along(quadric, view, log_scale.where(ok, 0.0))
        return self._accept(fit, drawn, ok, prepared, use, window)[0]

    def _ray(self, points: Tensor, mask: Tensor, origin: Tensor):
        """The depth camera's noise model (`RayNoise`) with the camera at ``origin (B, d)`` of the frame the residuals
        are computed in, for the crops in a camera frame (as `crop_window` tells them); None at ``grazing`` 1."""
        if self.grazing >= 1 or self.dim != 3:
            return None
        in_camera = torch.isfinite(crop_window(points, mask)).all(-1)
        return ray_noise(origin, in_camera, self.grazing, self.lateral_noise)

    def _thresholds(self, points: Tensor, mask: Tensor) -> Tensor:
        """Each cloud's threshold in metres ``(B,)``: ``threshold + depth_noise · z²`` at the median depth z of its
        points in ``mask``."""
        tau = torch.full(mask.shape[:1], self.threshold, dtype=torch.float64, device=points.device)
        if not self.depth_noise:
            return tau
        z = torch.where(mask, points[..., 2].to(tau.dtype), torch.nan).nanmedian(1).values
        return tau + self.depth_noise * z.nan_to_num(0.0).square()

    def _search(self, design, prepared, limits, threshold_sq, subsets, scored, scored_valid):
        """The hypothesis loop: solve, filter and score chunk by chunk with each cloud's own adaptive stop.

        Minimal samples come from ``design``; hypotheses are scored against ``scored`` (the same, or the monomials
        of an even subset of each cloud, ``scored_valid (B,)`` points). Returns the ``lo_candidates`` best keys and
        coefficients per cloud, and per cloud the valid and the used hypothesis counts."""
        batch, _, num_coeffs = design.shape
        num_points = scored.shape[1]
        best_key = design.new_full((batch, self.lo_candidates), -torch.inf, dtype=torch.float64)
        best_coeffs = design.new_zeros((batch, self.lo_candidates, num_coeffs))
        num_valid = torch.zeros(batch, dtype=torch.long, device=design.device)
        used = torch.zeros(batch, dtype=torch.long, device=design.device)  # hypotheses each cloud drew
        running = torch.full((batch,), -torch.inf, dtype=torch.float64, device=design.device)  # its best key
        done = torch.zeros(batch, dtype=torch.bool, device=design.device)  # its adaptive stop was reached
        chunk = max(1, min(self.num_hypotheses, self.chunk_elements // max(1, batch * num_points)))
        # One scratch buffer for every chunk's (B, 2·Hc, N) product: fresh allocations cost more than the math.
        buffer = design.new_empty(batch * 2 * chunk * num_points)
        drawn = 0
        while drawn < subsets.shape[1] and not bool(done.all()):
            index = subsets[:, drawn : drawn + chunk]  # (B, Hc, K)
            width_chunk = index.shape[1]
            # advanced indexing copies whole rows: twice as fast as gather with an expanded index, the same values
            rows = design[torch.arange(batch, device=design.device).unsqueeze(-1), index.reshape(batch, -1)]
            coeffs, ok = solve_minimal(rows.view(batch, width_chunk, self.sample_size, num_coeffs))
            valid = ok & self._filter(coeffs, limits, prepared) & prepared.enough.unsqueeze(-1)
            key = torch.full(valid.shape, -torch.inf, dtype=torch.float64, device=design.device)
            support = key.clone() if self.marginal else key  # what the adaptive stop counts
            width = int(valid.sum(1).max())
            if width:
                # Score only the surviving hypotheses: gather the valid ones of every cloud to the front.
                order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :width]
                gathered = coeffs.gather(1, order.unsqueeze(-1).expand(-1, -1, num_coeffs))
                value, count = score_hypotheses(
                    scored, gathered, threshold_sq, self.residual, buffer, self.marginal, prepared.ray
                )
                kept = valid.gather(1, order)
                value = torch.where(kept, value, torch.full_like(value, -torch.inf))
                key.scatter_(1, order, value)  # back in drawing order (invalid ones stay −inf)
                if self.marginal:  # the stop needs an inlier count, not the marginal score
                    count = torch.where(kept, count.double(), torch.full_like(value, -torch.inf))
                    support.scatter_(1, order, count)
            use = ~done.unsqueeze(1).expand_as(valid)  # (B, Hc): the hypotheses each cloud takes
            if self.confidence is not None:
                # each cloud stops at the first hypothesis after which its own best needs no more: the same
                # hypothesis whatever the batch or the chunking
                best_so_far = torch.maximum(running.unsqueeze(1), support.cummax(1).values)  # (B, Hc)
                needed = self._required(best_so_far, scored_valid.unsqueeze(1))
                position = drawn + 1 + torch.arange(width_chunk, device=design.device)
                meets = position.unsqueeze(0) >= needed
                first = torch.where(meets.any(1), meets.to(torch.int8).argmax(1), width_chunk)
                use = use & (torch.arange(width_chunk, device=design.device).unsqueeze(0) <= first.unsqueeze(1))
                done = done | meets.any(1)
            key = torch.where(use, key, torch.full_like(key, -torch.inf))
            running = torch.maximum(running, torch.where(use, support, torch.full_like(key, -torch.inf)).amax(1))
            num_valid += (valid & use).sum(1)
            used += use.sum(1)
            best_key, best_coeffs = _merge_top(best_key, best_coeffs, key, coeffs, self.lo_candidates)
            drawn += width_chunk
        del buffer
        return best_key, best_coeffs, num_valid, used

    def _required(self, best_key: Tensor, num_points: Tensor) -> Tensor:
        """Hypotheses needed for ``confidence`` given the best inlier count so far (per cloud, per position):
        ``m = ln(1 − P) / ln(1 − w^K)`` with ``w`` the inlier ratio; infinite while no hypothesis is valid."""
        ratio = (best_key.ceil().clamp_min(0) / num_points.clamp_min(1)).clamp(0, 1)
        clean = ratio.double() ** self.sample_size
        required = math.log(1 - self.confidence) / torch.log1p(-clean.clamp(max=1 - 1e-12))
        return torch.where(clean > 0, required, torch.full_like(required, math.inf))

    def _optimize(self, design, prepared, limits, threshold_sq, key, coeffs, iterations):
        """LO step: Sampson-weighted refits on each candidate's inliers, kept where the score improves."""
        for _ in range(iterations):
            weights = refit_weights(design, coeffs, threshold_sq, self.residual, self.marginal, prepared.ray)
            refit, ok = weighted_refit(design, weights)
            ok = ok & self._filter(refit, limits, prepared) & torch.isfinite(key)
            new_key, _ = score_hypotheses(
                design, refit, threshold_sq, self.residual, marginal=self.marginal, ray=prepared.ray
            )
            better = ok & (new_key >= key)
            if not bool(better.any()):  # nothing moved: every later round would repeat this one exactly
                break
            key = torch.where(better, new_key, key)
            coeffs = torch.where(better.unsqueeze(-1), refit, coeffs)
        return key, coeffs


def silhouette_widths(fit: EllipsoidFit) -> Tensor:
    """``(B, 2)``: each fitted ellipsoid's angular width and height seen from the camera at the origin (its
    silhouette's x and y extents over its centre's depth; inf where the centre is within `MIN_DEPTH` or there is
    no fit)."""
    rotation, semiaxes, center = fit.rotation.double(), fit.semiaxes.double(), fit.center.double()
    half = (rotation * semiaxes.unsqueeze(-2)).square().sum(-1).sqrt()  # (B, 3): √Σₖ (Rᵢₖ aₖ)²
    widths = 2 * half[:, :2] / center[:, 2:]
    usable = (center[:, 2] > MIN_DEPTH) & torch.isfinite(widths).all(-1)
    return torch.where(usable.unsqueeze(-1), widths, torch.inf)


def _rows(window: Tensor | None, rows: Tensor | None, repeats: int = 1) -> Tensor | None:
    """``window`` at ``rows`` (or each row ``repeats`` times), None staying None."""
    if window is None:
        return None
    return window.repeat_interleave(repeats, 0) if rows is None else window[rows]


def _replace_rows(fit: EllipsoidFit, rows: Tensor, other: EllipsoidFit, take: Tensor) -> EllipsoidFit:
    """``fit`` with its ``rows`` replaced by ``other``'s where ``take`` (``other`` holds just those rows)."""
    values = {}
    for field in fields(EllipsoidFit):
        mine, theirs = getattr(fit, field.name), getattr(other, field.name)
        if mine is None or theirs is None:
            values[field.name] = mine
            continue
        merged = mine.clone()
        keep = take.view(-1, *[1] * (theirs.dim() - 1))
        merged[rows] = torch.where(keep, theirs.to(mine.dtype), mine[rows])
        values[field.name] = merged
    return EllipsoidFit(**values)


def _merge_top(best_key, best_coeffs, key, coeffs, keep):
    """Keep the ``keep`` highest-scoring hypotheses of the running set and a new chunk."""
    all_key = torch.cat([best_key, key], dim=1)
    all_coeffs = torch.cat([best_coeffs, coeffs.to(best_coeffs.dtype)], dim=1)
    top_key, top_index = all_key.topk(min(keep, all_key.shape[1]), dim=1)
    return top_key, all_coeffs.gather(1, top_index.unsqueeze(-1).expand(-1, -1, all_coeffs.shape[-1]))


@register_model("ransac_ellipse", kind="fitter")
class RansacEllipse(RansacEllipsoid):
    """The same fitter for 2D ellipses: 5-point samples, conic invariants, 2D filters."""

    def __init__(self, **kwargs):
        kwargs.setdefault("dim", 2)
        super().__init__(**kwargs)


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

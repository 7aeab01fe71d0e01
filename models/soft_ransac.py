"""Differentiable batched RANSAC for ellipsoids (DSAC-style soft selection), built from the hard fitter's ops.

Soft inlier scores (`models.ops.soft_score`), softmax hypothesis weights, the expected volume and its spread,
optional per-point weights and sampling logits, and a soft-weighted refit of the top hypotheses.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

from greenhouse_vision.models.ellipsoid import (
    EllipsoidFit,
    PreparedPoints,
    check_positive,
    fit_from_normalized,
    prepare_points,
)
from greenhouse_vision.models.ops import gradient_norm_quadric, num_coefficients, quadric_volume, sample_subsets
from greenhouse_vision.models.ops.hypotheses import (
    axis_filter,
    cloud_spread,
    far_design,
    inlier_mask,
    squared_residuals,
    weighted_refit,
)
from greenhouse_vision.models.ops.minimal import solve_minimal_differentiable
from greenhouse_vision.models.ops.soft_score import MIN_GRADIENT_SQ, fused_soft_scores
from greenhouse_vision.models.registry import register_model

__all__ = ["SAMPLINGS", "SoftFit", "SoftRansacEllipsoid"]

SAMPLINGS = ("uniform", "gumbel", "reinforce")


@dataclass
class SoftFit(EllipsoidFit):
    """An `EllipsoidFit` whose ``volume`` is the differentiable expectation over hypotheses, plus:

    Attributes:
        volume_std: ``(B,)`` m³, spread of the hypotheses' volumes under their weights (a confidence).
        hypothesis_weights: ``(B, H')`` softmax weights (drawn hypotheses, then refits).
        hypothesis_volumes: ``(B, H')`` m³ (0 where invalid).
        log_prob: ``(B,)`` log-probability of the drawn samples under the sampling logits (REINFORCE), or 0.
    """

    volume_std: Tensor = None
    hypothesis_weights: Tensor = None
    hypothesis_volumes: Tensor = None
    log_prob: Tensor = None


@register_model("soft_ransac", kind="fitter")
class SoftRansacEllipsoid(nn.Module):
    """Differentiable batched RANSAC for ellipsoids (DSAC-style soft selection over quadric hypotheses).

    Each cloud draws H nine-point samples (uniformly, or from per-point ``logits`` by Gumbel top-k), solves
    them, keeps the real ellipsoids that pass the axis filters, scores each by the soft inlier count
    ``Σ wᵢ σ(β(τ − dᵢ))`` on Sampson distances, weights them by ``softmax(α · score / Σw)`` and returns the
    expected volume (from the coefficients, no eigenvectors) and its standard deviation. The ``refit_top``
    best hypotheses are refitted by least squares weighted by their soft inliers and join the pool. Gradients
    reach the points, the per-point weights and (Gumbel straight-through, or REINFORCE via ``log_prob``) the
    sampling logits. As α and β grow it selects what the hard fitter selects from the same samples.

    Args:
        num_hypotheses: H per cloud.
        threshold: τ in metres. beta: sigmoid sharpness in 1/metres (default 5/τ).
        alpha: softmax temperature on the normalised soft score (> 0).
        sampling: ``uniform``, ``gumbel`` (straight-through) or ``reinforce``.
        refit_top: hypotheses refitted on their soft inliers (0: none).
        refit_iterations: soft refits in a row for each of them (converging further than the hard
            fitter's 3 + 1 keep-if-better steps).
        max_axis_ratio, max_axis_factor, min_semiaxis, max_semiaxis: the hard fitter's filters.
    """

    def __init__(
        self,
        num_hypotheses: int = 256,
        threshold: float = 0.002,
        beta: float | None = None,
        alpha: float = 1000.0,
        sampling: str = "uniform",
        refit_top: int = 4,
        refit_iterations: int = 5,
        max_axis_ratio: float = 2.0,
        max_axis_factor: float = 5.0,
        min_semiaxis: float | None = None,
        max_semiaxis: float | None = None,
    ):
        super().__init__()
        check_positive("threshold", threshold)
        check_positive("alpha", alpha)
        check_positive("beta", beta, allow_none=True)
        if sampling not in SAMPLINGS:
            raise ValueError(f"unknown sampling {sampling!r}; valid samplings: {list(SAMPLINGS)}")
        if num_hypotheses < 1 or refit_top < 0 or refit_iterations < 1:
            raise ValueError(
                "num_hypotheses and refit_iterations must be ≥ 1 and refit_top ≥ 0, "
                f"got {num_hypotheses}, {refit_iterations}, {refit_top}"
            )
        self.num_hypotheses, self.threshold, self.beta, self.alpha = num_hypotheses, threshold, beta, alpha
        self.sampling, self.refit_top, self.refit_iterations = sampling, refit_top, refit_iterations
        self.filters = (max_axis_ratio, max_axis_factor, min_semiaxis, max_semiaxis)
        self.dim, self.sample_size = 3, num_coefficients(3) - 1

    def settings(self) -> dict:
        """The fitter's settings as plain values (what `models.fitter.SoftRansacNumpy` takes)."""
        ratio, factor, low, high = self.filters
        return {
            "num_hypotheses": self.num_hypotheses,
            "threshold": self.threshold,
            "alpha": self.alpha,
            "beta": self.beta,
            "refit_top": self.refit_top,
            "refit_iterations": self.refit_iterations,
            "max_axis_ratio": ratio,
            "max_axis_factor": factor,
            "min_semiaxis": low,
            "max_semiaxis": high,
        }

    def forward(
        self,
        points: Tensor,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
        weights: Tensor | None = None,
        logits: Tensor | None = None,
        threshold: Tensor | None = None,
    ) -> SoftFit:
        """Fit every cloud softly.

        Args:
            points: ``(B, N, 3)`` metres (differentiable). mask: ``(B, N)`` bool.
            generator: seeds the samples (and the Gumbel noise).
            weights: ``(B, N)`` non-negative per-point weights (default 1); a cloud whose weights sum to 0 is
                an error.
            logits: ``(B, N)`` sampling logits, needed by ``gumbel`` and ``reinforce`` sampling.
            threshold: ``(B,)`` per-cloud τ in metres (> 0, differentiable) instead of the module's; β follows
                it as 5/τ unless ``beta`` was given.

        Returns:
            `SoftFit`; clouds with no valid hypothesis have ``found=False`` and ``volume`` 0 (never NaN, so a
            loss can mask them out without NaN gradients).
        """
        prepared = prepare_points(points, mask, self.dim, self.sample_size)
        point_weights = self._point_weights(weights, prepared)
        design = far_design(prepared.normalized, prepared.mask)  # (B, N, P)
        batch, num_points, num_coeffs = design.shape
        index, sample_weight, log_prob = self._sample(prepared, logits, generator)  # (B, H, K)
        rows = design.gather(1, index.reshape(batch, -1, 1).expand(-1, -1, num_coeffs))
        rows = rows.view(batch, self.num_hypotheses, self.sample_size, num_coeffs) * sample_weight.unsqueeze(-1)
        coeffs, ok = solve_minimal_differentiable(rows)  # (B, H, P); singular samples: ok False, no gradient
        spread = cloud_spread(prepared.normalized, prepared.mask)
        valid = ok & axis_filter(coeffs, spread, prepared.scale, *self.filters) & prepared.enough.unsqueeze(-1)
        coeffs = torch.where(valid.unsqueeze(-1), coeffs, _unit_sphere_like(coeffs))  # finite everywhere
        if threshold is None:
            tau = (self.threshold / prepared.scale).to(design.dtype)  # (B,) normalised
        else:
            if threshold.shape != prepared.scale.shape or not bool((threshold > 0).all()):
                raise ValueError(f"threshold must be a positive ({batch},) tensor, got shape {tuple(threshold.shape)}")
            tau = (threshold / prepared.scale).to(design.dtype)
        beta = (5.0 / tau) if self.beta is None else self.beta * prepared.scale.to(design.dtype)
        score = fused_soft_scores(design, coeffs, tau, beta, point_weights)  # (B, H)
        if self.refit_top:
            top = torch.where(valid, score, torch.full_like(score, -torch.inf)).topk(
                min(self.refit_top, self.num_hypotheses), dim=1
            )
            refit = coeffs.gather(1, top.indices.unsqueeze(-1).expand(-1, -1, num_coeffs))
            refit_valid = torch.isfinite(top.values)
            for _ in range(self.refit_iterations):  # iterated, like the hard fitter's local optimisation
                refit, refit_ok = self._soft_refit(design, refit, tau, beta, point_weights)
                refit_valid = refit_valid & refit_ok & axis_filter(refit, spread, prepared.scale, *self.filters)
                refit = torch.where(refit_valid.unsqueeze(-1), refit, _unit_sphere_like(refit))
            coeffs = torch.cat([coeffs, refit], dim=1)
            valid = torch.cat([valid, refit_valid], dim=1)
            score = torch.cat([score, fused_soft_scores(design, refit, tau, beta, point_weights)], dim=1)
        found = valid.any(1)
        logit = self.alpha * score / point_weights.sum(-1, keepdim=True)
        logit = torch.where(valid, logit, torch.full_like(logit, -torch.inf))
        # a cloud without any valid hypothesis gets a flat softmax (then zeroed): all −inf would give NaN
        probability = torch.softmax(torch.where(found.unsqueeze(1), logit, torch.zeros_like(logit)), dim=1)
        probability = torch.where(valid & found.unsqueeze(1), probability, torch.zeros_like(probability))
        safe = torch.where(valid.unsqueeze(-1), coeffs, _unit_sphere_like(coeffs))
        volumes = quadric_volume(safe) * prepared.scale.unsqueeze(-1).to(design.dtype) ** 3  # (B, H') m³
        volumes = torch.where(valid, volumes, torch.zeros_like(volumes))
        expected = (probability * volumes).sum(1)
        variance = (probability * (volumes - expected.unsqueeze(1)).square()).sum(1)
        best = probability.argmax(1)
        hard = coeffs.gather(1, best.view(-1, 1, 1).expand(-1, 1, num_coeffs))[:, 0].detach()
        with torch.no_grad():
            inliers = inlier_mask(design, hard.unsqueeze(1), tau.square(), "sampson")[:, 0] & prepared.mask
        drawn = torch.full((batch,), self.num_hypotheses, dtype=torch.long, device=design.device)
        fit = fit_from_normalized(hard, prepared, inliers, found, drawn, valid[:, : self.num_hypotheses].sum(1))
        values = {f.name: getattr(fit, f.name) for f in fields(EllipsoidFit)}
        values["volume"] = expected
        return SoftFit(
            **values,
            volume_std=variance.clamp_min(1e-30).sqrt() * found,
            hypothesis_weights=probability,
            hypothesis_volumes=volumes,
            log_prob=log_prob,
        )

    @staticmethod
    def _soft_refit(design, coefficients, tau, beta, point_weights) -> tuple[Tensor, Tensor]:
        """Least squares weighted by each hypothesis's soft inliers (Sampson-weighted, as the hard LO step)."""
        distance = _sampson(design, coefficients)
        soft = torch.sigmoid(beta.view(-1, 1, 1) * (tau.view(-1, 1, 1) - distance))
        grad_sq = gradient_norm_quadric(coefficients) @ design.transpose(1, 2)
        refit, ok = weighted_refit(design, soft * point_weights.unsqueeze(1) / grad_sq.clamp_min(1e-6), ridge=1e-10)
        return refit.to(design.dtype), ok

    def _point_weights(self, weights: Tensor | None, prepared: PreparedPoints) -> Tensor:
        mask = prepared.mask.to(prepared.normalized.dtype)
        if weights is None:
            return mask
        if weights.shape != prepared.mask.shape:
            raise ValueError(f"weights must have shape {tuple(prepared.mask.shape)}, got {tuple(weights.shape)}")
        if bool((weights < 0).any()):
            raise ValueError("weights must be non-negative")
        weights = weights.to(mask.dtype) * mask
        empty = (weights.sum(-1) <= 0).nonzero().flatten().tolist()
        if empty:
            raise ValueError(f"point weights sum to 0 in clouds {empty}; give every cloud some weight")
        return weights

    def _sample(self, prepared: PreparedPoints, logits: Tensor | None, generator):
        """Sample indices ``(B, H, K)``, a per-row factor for straight-through gradients, and log-probabilities."""
        batch, num_points = prepared.mask.shape
        dtype = prepared.normalized.dtype
        ones = torch.ones(batch, self.num_hypotheses, self.sample_size, dtype=dtype, device=prepared.mask.device)
        zero = torch.zeros(batch, dtype=dtype, device=prepared.mask.device)
        if self.sampling == "uniform":
            return sample_subsets(prepared.mask, self.num_hypotheses, self.sample_size, generator), ones, zero
        if logits is None or logits.shape != prepared.mask.shape:
            got = None if logits is None else tuple(logits.shape)
            raise ValueError(f"{self.sampling} sampling needs logits of shape {tuple(prepared.mask.shape)}, got {got}")
        masked = torch.where(prepared.mask, logits.to(dtype), torch.full_like(logits, -torch.inf, dtype=dtype))
        uniform = torch.rand(
            batch, self.num_hypotheses, num_points, generator=generator, dtype=dtype, device=logits.device
        ).clamp(1e-12, 1 - 1e-12)
        perturbed = masked.unsqueeze(1) - torch.log(-torch.log(uniform))  # Gumbel top-k = Plackett-Luce samples
        index = perturbed.topk(self.sample_size, dim=-1).indices  # (B, H, K)
        chosen = masked.unsqueeze(1).expand(-1, self.num_hypotheses, -1).gather(-1, index)  # (B, H, K)
        if self.sampling == "gumbel":
            soft = torch.softmax(perturbed, dim=-1).gather(-1, index)
            return index, 1 + soft - soft.detach(), zero  # value 1, gradient of the soft sample
        # Plackett-Luce log-probability of the ordered sample, for REINFORCE with a baseline
        remaining = torch.logsumexp(masked, dim=-1, keepdim=True).unsqueeze(1).expand(-1, self.num_hypotheses, 1)
        log_prob = []
        removed = torch.full_like(remaining, -torch.inf)
        for step in range(self.sample_size):
            current = chosen[..., step : step + 1]
            normaliser = _log_sub_exp(remaining, removed)
            log_prob.append(current - normaliser)
            removed = torch.logaddexp(removed, current)
        return index, ones, torch.cat(log_prob, -1).sum((1, 2))


def _sampson(design: Tensor, coefficients: Tensor) -> Tensor:
    """Sampson distances ``(B, L, N)`` for a few hypotheses, with the differentiable mode's gradient floor."""
    return squared_residuals(design, coefficients, "sampson", MIN_GRADIENT_SQ).clamp_min(1e-12).sqrt()


def _log_sub_exp(a: Tensor, b: Tensor) -> Tensor:
    """log(exp(a) − exp(b)) for a ≥ b."""
    return a + torch.log1p(-torch.exp((b - a).clamp(max=-1e-12)))


def _unit_sphere_like(coefficients: Tensor) -> Tensor:
    sphere = torch.zeros_like(coefficients)
    sphere[..., :3] = 1.0
    sphere[..., -1] = -1.0
    return sphere

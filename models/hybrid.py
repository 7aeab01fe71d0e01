"""Hybrid volume model: PointNet++ tells the differentiable RANSAC which points to trust.

A PointNet++ encoder (`PointNet2Volume`'s set abstraction) gives a global feature; a per-point head on the
first stage's features, propagated back to every point (PointNet++'s inverse-distance interpolation), and on
that global feature predicts an inlier weight and a sampling logit per point, and a
per-cloud inlier threshold. `SoftRansacEllipsoid` turns them into an ellipsoid and a volume, and a small
correction head, fed the fit's own statistics, adjusts its log-volume. Trained end to end on the volume loss.
Where the fitter finds no ellipsoid the encoder's own regression head answers, so every crop gets a volume.

ONNX export covers everything but the fitter (random sampling and batched solves have no ONNX operators): the
robot's runtime runs the graph twice around a numpy port of the fitter (`models.fitter.soft`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from greenhouse_vision.models.ops.grouping import gather_points, knn_query, square_distance
from greenhouse_vision.models.pointnet2 import PointNet2Volume, _mlp
from greenhouse_vision.models.registry import register_model
from greenhouse_vision.models.soft_ransac import SAMPLINGS, SoftRansacEllipsoid

__all__ = ["HybridRansacVolume"]

_MIN_WEIGHT = 1e-3  # floor of the point weights: a cloud never has all-zero weights


class HybridParts(NamedTuple):
    """`HybridRansacVolume.network`'s output: the encoder's ``regression`` dict, the ``context (B, 64)`` feature,
    ``weights (B, N)`` and sampling ``logits (B, N)`` per point, and the inlier ``threshold (B,)`` in metres."""

    regression: dict
    context: Tensor
    weights: Tensor
    logits: Tensor
    threshold: Tensor


@register_model("hybrid_ransac", kind="regressor")
class HybridRansacVolume(nn.Module):
    """PointNet++ point weights and threshold → differentiable RANSAC → volume (m³).

    Args:
        preset: the encoder's `PointNet2Volume` preset (``paper`` or ``large``).
        num_points: the point count the model is trained at (runtimes subsample larger crops to it).
        threshold: the fitter's base inlier threshold τ₀, metres.
        adaptive_threshold: predict a per-cloud τ = τ₀·exp(t), t = tanh(·) ∈ (−1, 1) (noise differs with distance
            and sensor). Off by default: trained on the volume loss alone, τ ran to its lower bound within 150
            steps on noisy_segment crops (the loss's local gradient favours tighter fits) and the fits got worse.
        num_hypotheses, alpha, refit_top, refit_iterations, min_semiaxis, max_semiaxis, max_axis_ratio:
            `SoftRansacEllipsoid`'s.
        sampling: ``uniform`` or ``gumbel`` (minimal samples drawn from the predicted logits, straight-through).
        neighbours: first-stage centroids each point's features are interpolated from (inverse distance).
        point_widths: hidden widths of the per-point head.
        correction: learn a log-volume correction of the fit from its statistics and the global feature.
        gate: learn, per crop, how far to trust the fit against the encoder's regression (log-volume
            g·fit + (1 − g)·regression, g from the same features; starts at g ≈ 0.95): for cluttered crops, where
            a valid ellipsoid can be a leaf or a neighbour.
        depth_threshold: τ grows with the crop's depth z as τ₀ + depth_threshold·z² (metres per m²; a RealSense
            D4xx has σ_z ≈ 0.0025·z²), for sensor noise that grows with distance.
        fit_dtype: ``float64`` (default: the minimal solves of noisy partial views need it) or ``float32``.
        encoder_args: further `PointNet2Volume` arguments (``unit``, ``volume_prior_cm3``, widths, ...).
    """

    padding = "mask"  # repeated points would enter the fitter's minimal samples

    def __init__(
        self,
        preset: str = "paper",
        num_points: int = 512,
        threshold: float = 0.0005,
        adaptive_threshold: bool = False,
        num_hypotheses: int = 256,
        alpha: float = 1000.0,
        sampling: str = "uniform",
        refit_top: int = 4,
        refit_iterations: int = 5,
        min_semiaxis: float | None = None,
        max_semiaxis: float | None = None,
        max_axis_ratio: float = 2.0,
        neighbours: int = 3,
        point_widths: Sequence[int] = (64, 32),
        correction: bool = True,
        gate: bool = False,
        depth_threshold: float = 0.0,
        fit_dtype: str = "float64",
        **encoder_args,
    ):
        super().__init__()
        if sampling not in SAMPLINGS[:2]:
            raise ValueError(f"hybrid sampling must be 'uniform' or 'gumbel', got {sampling!r}")
        if fit_dtype not in ("float32", "float64"):
            raise ValueError(f"fit_dtype must be 'float32' or 'float64', got {fit_dtype!r}")
        if depth_threshold < 0:
            raise ValueError(f"depth_threshold must be ≥ 0, got {depth_threshold}")
        if neighbours < 1:
            raise ValueError(f"neighbours must be ≥ 1, got {neighbours}")
        self.encoder = PointNet2Volume(preset, num_points=num_points, **encoder_args)
        self.fitter = SoftRansacEllipsoid(
            num_hypotheses=num_hypotheses,
            threshold=threshold,
            alpha=alpha,
            sampling=sampling,
            refit_top=refit_top,
            refit_iterations=refit_iterations,
            min_semiaxis=min_semiaxis,
            max_semiaxis=max_semiaxis,
            max_axis_ratio=max_axis_ratio,
        )
        self.preset, self.num_points, self.threshold = preset, num_points, threshold
        self.adaptive_threshold, self.correction, self.neighbours = adaptive_threshold, correction, neighbours
        self.gate, self.depth_threshold = gate, depth_threshold
        self.fit_dtype = getattr(torch, fit_dtype)
        global_width = self.encoder.head[0].in_features
        local_width = self.encoder.stages[0].out_channels
        self.global_proj = nn.Sequential(nn.Linear(global_width, 64), nn.ReLU(inplace=True))
        self.point_mlp = _mlp(point_widths, local_width + 64 + 3, dims=1)
        self.point_out = nn.Conv1d(point_widths[-1], 2, 1)  # inlier-weight logit, sampling logit
        nn.init.zeros_(self.point_out.weight)
        with torch.no_grad():  # start near soft RANSAC: weights σ(3) ≈ 0.95 for every point, flat sampling
            self.point_out.bias.copy_(torch.tensor([3.0, 0.0]))
        if adaptive_threshold:  # heads exist only when used: DDP refuses parameters that get no gradient
            self.threshold_head = nn.Linear(global_width, 1)
            nn.init.zeros_(self.threshold_head.weight)
            nn.init.zeros_(self.threshold_head.bias)
        if correction:
            self.correction_head = nn.Sequential(nn.Linear(64 + 8, 64), nn.ReLU(inplace=True), nn.Linear(64, 1))
            nn.init.zeros_(self.correction_head[-1].weight)
            nn.init.zeros_(self.correction_head[-1].bias)
        if gate:
            self.gate_head = nn.Sequential(nn.Linear(64 + 8, 64), nn.ReLU(inplace=True), nn.Linear(64, 1))
            nn.init.zeros_(self.gate_head[-1].weight)
            nn.init.constant_(self.gate_head[-1].bias, 3.0)

    def forward(
        self,
        points: Tensor,
        mask: Tensor | None = None,
        colors: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Fit every cloud.

        Args:
            points: ``(B, N, 3)`` metres (N ≥ 9 valid points for a fit). mask: ``(B, N)`` bool.
            colors: ``(B, N, 3)`` for an encoder built with ``use_colors``.
            generator: seeds the fitter's samples.

        Returns:
            ``volume (B,)`` m³, ``log_volume (B,)`` log cm³, ``aux_log_volume`` (the encoder's regression),
            the encoder's ``semiaxes`` / ``log_semiaxes``, ``point_weights (B, N)``, ``threshold (B,)`` metres,
            ``found (B,)`` (False: the regression answered) and ``fit_log_volume (B,)``.
        """
        if mask is None:
            mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
        parts = self.network(points, mask, colors)
        fit = self.fitter(
            points.to(self.fit_dtype),
            mask,
            generator=generator,
            weights=parts.weights.to(self.fit_dtype),
            logits=parts.logits.to(self.fit_dtype) if self.fitter.sampling == "gumbel" else None,
            threshold=parts.threshold.to(self.fit_dtype) if self.depth_threshold or self.adaptive_threshold else None,
        )
        statistics = (fit.volume, fit.volume_std, fit.semiaxes, fit.num_inliers, fit.found)
        log_volume, fit_log = self.combine(parts.context, parts.regression["log_volume"], mask.sum(-1), *statistics)
        regression = parts.regression
        return {
            "volume": torch.exp(log_volume) * 1e-6,
            "log_volume": log_volume,
            "aux_log_volume": regression["log_volume"],
            "semiaxes": regression["semiaxes"],
            "log_semiaxes": regression["log_semiaxes"],
            "fit_log_volume": torch.where(fit.found, fit_log, torch.full_like(fit_log, math.nan)),
            "point_weights": parts.weights,
            "threshold": parts.threshold.to(points.dtype),
            "found": fit.found,
        }

    def network(self, points: Tensor, mask: Tensor, colors: Tensor | None = None) -> HybridParts:
        """Everything before the fitter: the encoder's regression, point weights and logits, the threshold."""
        encoding = self.encoder.encode(points, mask, colors)
        regression = self.encoder.predict(encoding.pooled)
        context = self.global_proj(encoding.pooled)  # (B, 64)
        xyz = encoding.xyz  # (B, N, 3) network units
        local = _propagate(xyz, *encoding.levels[0], self.neighbours)  # (B, N, C₁): PointNet++ feature propagation
        per_point = torch.cat([local, xyz, context.unsqueeze(1).expand(-1, xyz.shape[1], -1)], -1)
        out = self.point_out(self.point_mlp(per_point.transpose(1, 2)))  # (B, 2, N)
        weights = torch.where(mask, torch.sigmoid(out[:, 0]).clamp_min(_MIN_WEIGHT), 0.0)
        depth = encoding.centroid[:, 0, 2].detach().clamp_min(0)
        threshold = self.threshold + self.depth_threshold * depth.square()  # metres
        if self.adaptive_threshold:
            threshold = threshold * torch.exp(torch.tanh(self.threshold_head(encoding.pooled)[:, 0]))  # smooth
        return HybridParts(regression, context, weights, out[:, 1], threshold)

    def combine(
        self,
        context: Tensor,
        regression_log: Tensor,
        num_valid: Tensor,
        volume: Tensor,
        volume_std: Tensor,
        semiaxes: Tensor,
        num_inliers: Tensor,
        found: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """`network`'s ``context`` and regression log-volume, the crop's valid point count and the fit's
        statistics (volume and its std in m³, semi-axes in m, inlier count, found) → ``log_volume (B,)`` (log cm³)
        and the fit's own log-volume."""
        dtype = context.dtype
        fit_volume = torch.where(found, volume, torch.ones_like(volume)).clamp_min(1e-12)
        fit_log = torch.log(fit_volume * 1e6).to(dtype)
        log_volume = fit_log
        if self.correction or self.gate:
            statistics = (volume, volume_std, semiaxes, num_inliers, found)
            features = torch.cat([context, self._fit_features(*statistics, fit_log, regression_log, num_valid)], -1)
            if self.correction:
                log_volume = log_volume + 0.5 * torch.tanh(self.correction_head(features)[:, 0])  # bounded
            if self.gate:
                trust = torch.sigmoid(self.gate_head(features)[:, 0])
                log_volume = trust * log_volume + (1 - trust) * regression_log
        return torch.where(found, log_volume, regression_log), fit_log

    def _fit_features(self, volume, volume_std, semiaxes, num_inliers, found, fit_log, regression_log, num_valid):
        """The fit's own statistics, ``(B, 8)`` (zeros where no fit was found): the correction and gate read them."""
        dtype = fit_log.dtype
        prior = self.encoder.log_volume_prior
        safe_axes = torch.where(found.unsqueeze(-1), semiaxes, torch.full_like(semiaxes, 0.01))
        log_axes = torch.log(safe_axes.clamp_min(1e-4) * 100).to(dtype) - self.encoder.log_axis_prior
        spread = (volume_std / volume.clamp_min(1e-12)).clamp(0, 10).to(dtype)
        ratio = (num_inliers / num_valid.clamp_min(1)).to(dtype)
        elongation = torch.log(safe_axes[:, :1] / safe_axes[:, 2:].clamp_min(1e-6)).to(dtype)
        features = torch.cat(
            [
                (fit_log - prior).unsqueeze(-1),
                log_axes,
                torch.log1p(spread).unsqueeze(-1),
                ratio.unsqueeze(-1),
                (regression_log - fit_log).unsqueeze(-1),
                elongation,
            ],
            dim=-1,
        )
        return torch.where(found.unsqueeze(-1), features, torch.zeros_like(features))


def _propagate(xyz: Tensor, centroids: Tensor, features: Tensor, k: int) -> Tensor:
    """Features of the ``k`` nearest centroids interpolated at every point by inverse squared distance.

    ``xyz (B, N, 3)``, ``centroids (B, S, 3)``, ``features (B, S, C)`` → ``(B, N, C)``.
    """
    k = min(k, centroids.shape[1])
    index = knn_query(centroids, xyz, k)  # (B, N, k)
    distance = square_distance(xyz, centroids).gather(-1, index)  # (B, N, k)
    # clamp, not + 1e-8: the ONNX exporter's optimiser folds the addition of a tiny constant away (→ 1/0 = inf)
    weight = 1.0 / distance.clamp_min(1e-8)
    weight = weight / weight.sum(-1, keepdim=True)
    return (gather_points(features, index) * weight.unsqueeze(-1)).sum(2)

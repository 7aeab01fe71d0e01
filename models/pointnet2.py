"""A PointNet++ volume regressor in plain torch: set abstraction with FPS + ball query, global max-pool, FC head.

Follows the single-scale-grouping classification network of Qi et al. (2017), sized like the reference thesis's
regressor (preset ``paper``, 393 025 parameters). Sampling and grouping come from `models.ops.grouping`, so the
network runs on CPU or CUDA without extensions and exports to ONNX with a dynamic batch and point count.

Inputs stay in metres: each cloud is centred on its centroid and divided by a fixed ``unit`` (not by its own
size, which would remove the volume). The head predicts log-volume (and optionally log semi-axes) around a
prior; the depth of the centroid is fed to the head because the sensor's noise grows with distance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn

from greenhouse_vision.models.ops.grouping import ball_query, dense_points, farthest_point_sample, gather_points
from greenhouse_vision.models.registry import register_model

__all__ = ["PointNet2Volume", "SetAbstraction", "StageSpec", "Encoding", "PRESETS", "roll"]


# the uncertainty head's log Laplace scale: its value at initialisation (a 10 % error) and its bounds (0.1 %, 5×)
LOG_SCALE_PRIOR, LOG_SCALE_MIN, LOG_SCALE_MAX = math.log(0.1), math.log(1e-3), math.log(5.0)


@dataclass(frozen=True)
class StageSpec:
    """One set-abstraction stage: ``num_samples`` centroids, ``k`` neighbours within ``radius`` metres."""

    num_samples: int
    radius: float
    k: int
    widths: tuple[int, ...]


PRESETS: dict[str, dict] = {
    # 392 876 parameters with the semi-axis head (the reference thesis: 393 025).
    "paper": {
        "stages": (StageSpec(128, 0.012, 32, (32, 32, 64)), StageSpec(32, 0.03, 32, (64, 64, 128))),
        "global_widths": (128, 256, 512),
        "head_widths": (264, 200),
    },
    # About 1.5 M parameters: the original PointNet++ SSG widths with fewer centroids.
    "large": {
        "stages": (StageSpec(256, 0.01, 32, (64, 64, 128)), StageSpec(64, 0.025, 48, (128, 128, 256))),
        "global_widths": (256, 512, 1024),
        "head_widths": (512, 256),
    },
}


def _mlp(widths: Sequence[int], in_channels: int, dims: int) -> nn.Sequential:
    conv, norm = (nn.Conv1d, nn.BatchNorm1d) if dims == 1 else (nn.Conv2d, nn.BatchNorm2d)
    layers: list[nn.Module] = []
    for width in widths:
        layers += [conv(in_channels, width, 1, bias=False), norm(width), nn.ReLU(inplace=True)]
        in_channels = width
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """FPS centroids, ball-query groups, a shared MLP on (offset / radius, features), max over each group."""

    def __init__(self, spec: StageSpec, in_channels: int, unit: float):
        super().__init__()
        self.spec = spec
        self.radius = spec.radius / unit  # in the network's normalised coordinates
        self.mlp = _mlp(spec.widths, in_channels + 3, dims=2)
        self.out_channels = spec.widths[-1]

    def forward(
        self, xyz: Tensor, features: Tensor | None, mask: Tensor | None, views: int = 1
    ) -> tuple[Tensor, Tensor]:
        """``xyz (B, N, 3)``, ``features (V·B, N, C)`` or None, ``mask (B, N)`` → centroids ``(B, S, 3)``,
        features ``(V·B, S, C')``.

        With ``views`` V > 1 the MLP reads V rolls of each group about the optical axis (`roll`, view-major), while
        the centroids and groups are found once: a roll keeps every distance, so farthest-point sampling and the
        ball query would choose the same points in each view. The centroids returned are the unrolled ones. The
        ball query reads the distances the sampling computed on its way.
        """
        samples, distances = farthest_point_sample(xyz, self.spec.num_samples, mask, distances=True)
        centroids = gather_points(xyz, samples)
        group = ball_query(xyz, centroids, self.radius, self.spec.k, mask, distances)  # (B, S, K)
        grouped = roll((gather_points(xyz, group) - centroids.unsqueeze(2)) / self.radius, views)
        if features is not None:
            grouped = torch.cat([grouped, gather_points(features, group.repeat(views, 1, 1))], dim=-1)
        out = self.mlp(grouped.permute(0, 3, 1, 2)).amax(dim=-1)  # (V·B, C', S)
        return centroids, out.transpose(1, 2)


def roll(values: Tensor, views: int) -> Tensor:
    """``values (B, ..., 3)`` rolled about the z (optical) axis by 0, 360°/V, ... → ``(V·B, ..., 3)``, view-major
    (``values`` itself for V = 1)."""
    if views == 1:
        return values
    angles = torch.arange(views, dtype=values.dtype, device=values.device) * (2 * math.pi / views)
    shape = (views,) + (1,) * values.dim()
    c, s = torch.cos(angles).view(shape[:-1]), torch.sin(angles).view(shape[:-1])
    x, y, z = values.unbind(-1)
    rolled = torch.stack([c * x - s * y, s * x + c * y, z.expand(views, *z.shape)], dim=-1)
    return rolled.flatten(0, 1)


class Encoding(NamedTuple):
    """`PointNet2Volume.encode`: ``pooled (B, C)`` global feature, ``xyz (B, N, 3)`` the cloud in network units
    (centred, divided by ``unit``; padding rows hold no point), ``centroid (B, 1, 3)`` metres and, per
    set-abstraction stage, its centroids ``(B, S, 3)`` and features ``(B, S, C)``."""

    pooled: Tensor
    xyz: Tensor
    centroid: Tensor
    levels: tuple[tuple[Tensor, Tensor], ...]


@register_model("pointnet2_volume", kind="regressor")
class PointNet2Volume(nn.Module):
    """PointNet++ regressor: a fruit crop in metres → its volume in m³.

    Args:
        preset: ``"paper"`` or ``"large"``; ``stages``, ``global_widths`` and ``head_widths`` override it.
        stages: set-abstraction stages as `StageSpec` or ``(num_samples, radius_m, k, widths)``.
        global_widths: MLP before the global max-pool.
        head_widths: hidden widths of the fully connected head.
        dropout: dropout before each hidden FC layer's output.
        use_colors: take ``colors (B, N, 3)`` in [0, 1] as point features.
        depth_feature: feed the centroid's depth (z, metres) to the head.
        semiaxes_head: also predict the three semi-axes (an auxiliary training target).
        uncertainty_head: also predict the Laplace scale of the log-volume's error (``log_volume_scale``, a
            heteroscedastic head trained by `models.losses.VolumeLoss`'s ``scale_weight`` term): how far this
            crop's answer is likely to be off, an uncertainty feature of the calibration
            (docs/methods/uncertainty.md).
        unit: metres per normalised unit (a fixed scale, so size is kept).
        volume_prior_cm3: the head's output is log-volume relative to this.
        num_points: the point count the network is trained at; runtimes subsample larger crops to it.
        density_filter: when set, the network reads only the points whose ``density_k``-th neighbour lies within
            this many times the cloud's median such distance (`models.ops.grouping.dense_points`): isolated
            outliers then neither draw FPS centroids nor shift the centroid. None reads every point.
        density_k: the neighbour rank of the density filter.
        test_rotations: in eval mode, average the head's log-volume over this many rolls of the crop about the
            optical axis (0°, 360°/K, ...), the training augmentation's rotations: the network is not exactly
            invariant to them, and the mean of K views is a better estimate than one (test-time augmentation;
            K times the compute). Inference only; training and `encode` / `predict` ignore it.

    Trained on crops resampled to ``num_points`` with repeats, it reads a masked, zero-padded crop as a sparser
    cloud than any it saw: `padding` tells evaluation and the ONNX runtime to feed it resampled crops too.
    """

    padding = "repeat"

    def __init__(
        self,
        preset: str = "paper",
        stages: Sequence[StageSpec | Sequence] | None = None,
        global_widths: Sequence[int] | None = None,
        head_widths: Sequence[int] | None = None,
        dropout: float = 0.3,
        use_colors: bool = False,
        depth_feature: bool = True,
        semiaxes_head: bool = True,
        uncertainty_head: bool = False,
        unit: float = 0.05,
        volume_prior_cm3: float = 100.0,
        num_points: int = 512,
        density_filter: float | None = None,
        density_k: int = 8,
        test_rotations: int = 1,
    ):
        super().__init__()
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; valid presets: {sorted(PRESETS)}")
        if unit <= 0 or volume_prior_cm3 <= 0:
            raise ValueError("unit and volume_prior_cm3 must be > 0")
        if (density_filter is not None and density_filter < 1) or density_k < 1:
            raise ValueError(f"density_filter must be None or ≥ 1 and density_k ≥ 1, got {density_filter}, {density_k}")
        if test_rotations < 1:
            raise ValueError(f"test_rotations must be ≥ 1, got {test_rotations}")
        base = PRESETS[preset]
        stages = [
            s if isinstance(s, StageSpec) else StageSpec(int(s[0]), float(s[1]), int(s[2]), tuple(s[3]))
            for s in (stages or base["stages"])
        ]
        self.preset = preset
        self.unit = unit
        self.use_colors = use_colors
        self.depth_feature = depth_feature
        self.semiaxes_head = semiaxes_head
        self.uncertainty_head = uncertainty_head
        self.num_points = num_points
        self.density_filter = density_filter
        self.density_k = density_k
        self.test_rotations = test_rotations
        self.log_volume_prior = math.log(volume_prior_cm3)
        # The semi-axes of a sphere of the prior volume, in cm.
        self.log_axis_prior = math.log((3 * volume_prior_cm3 / (4 * math.pi)) ** (1 / 3))

        channels = 3 if use_colors else 0
        self.stages = nn.ModuleList()
        for spec in stages:
            stage = SetAbstraction(spec, channels, unit)
            self.stages.append(stage)
            channels = stage.out_channels
        global_widths = tuple(global_widths or base["global_widths"])
        self.global_mlp = _mlp(global_widths, channels + 3, dims=1)
        layers: list[nn.Module] = []
        width = global_widths[-1] + int(depth_feature)
        for hidden in head_widths or base["head_widths"]:
            layers += [nn.Linear(width, hidden, bias=False), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True)]
            layers.append(nn.Dropout(dropout))
            width = hidden
        layers.append(nn.Linear(width, 1 + 3 * int(semiaxes_head) + int(uncertainty_head)))
        self.head = nn.Sequential(*layers)
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, points: Tensor, mask: Tensor | None = None, colors: Tensor | None = None) -> dict[str, Tensor]:
        """Predict volumes.

        Args:
            points: ``(B, N, 3)`` metres, camera frame, N ≥ 1 (any N: stages repeat samples when N is small).
            mask: ``(B, N)`` bool, valid points (padding may hold anything, NaN included).
            colors: ``(B, N, 3)`` in [0, 1], needed when built with ``use_colors``.

        Returns:
            ``volume (B,)`` m³, ``log_volume (B,)`` (natural log of cm³), with the semi-axis head
            ``semiaxes (B, 3)`` metres and ``log_semiaxes (B, 3)`` (log cm), with the uncertainty head
            ``log_volume_scale (B,)`` (log of the predicted Laplace scale of the log-volume's error; with
            test-time rolls the mean over the views), and with ``test_rotations`` > 1 in eval mode
            ``log_volume_spread (B,)``: the std of the views' log-volumes.
        """
        views = 1 if self.training else self.test_rotations
        if views == 1:
            return self.predict(self.encode(points, mask, colors).pooled)
        # the K rolls share one sampling and grouping (`SetAbstraction.forward`): K times the MLPs, not the FPS
        out = self.head(self.encode(points, mask, colors, views).pooled).unflatten(0, (views, points.shape[0]))
        result = self._outputs(out.mean(0))
        result["log_volume_spread"] = out[..., 0].std(0)  # the views' disagreement: an uncertainty feature
        return result

    def encode(
        self, points: Tensor, mask: Tensor | None = None, colors: Tensor | None = None, views: int = 1
    ) -> Encoding:
        """The head's input: the global feature (with the depth feature) and the normalised cloud. With ``views``
        V > 1, ``pooled`` is ``(V·B, C)``: the features of V rolls of each crop about the optical axis (view-major;
        the depth feature is the same in each), found from one sampling and grouping; ``xyz``, ``centroid`` and
        the levels' centroids are the unrolled crop's, the levels' features per view."""
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (B, N, 3), got {tuple(points.shape)}")
        if mask is not None:
            points = torch.where(mask.unsqueeze(-1), points, torch.zeros_like(points))
        if self.density_filter is not None:
            mask = dense_points(points, self.density_k, self.density_filter, mask)
        if mask is not None:
            weight = mask.to(points.dtype).unsqueeze(-1)
            centroid = (points * weight).sum(1, keepdim=True) / weight.sum(1, keepdim=True).clamp_min(1)
        else:
            centroid = points.mean(1, keepdim=True)
        xyz = (points - centroid) / self.unit
        normalised = xyz
        features = None
        if self.use_colors:
            if colors is None:
                raise ValueError("this model was built with use_colors=True; pass colors (B, N, 3) in [0, 1]")
            features = colors.to(points.dtype).repeat(views, 1, 1)
        levels = []
        for index, stage in enumerate(self.stages):
            xyz, features = stage(xyz, features, mask if index == 0 else None, views)
            levels.append((xyz, features))
        pooled = self.global_mlp(torch.cat([roll(xyz, views), features], dim=-1).transpose(1, 2)).amax(dim=-1)
        if self.depth_feature:
            pooled = torch.cat([pooled, (centroid[:, 0, 2:] - 1.0).repeat(views, 1)], dim=-1)
        return Encoding(pooled, normalised, centroid, tuple(levels))

    def predict(self, pooled: Tensor) -> dict[str, Tensor]:
        """The fully connected head on `encode`'s global feature."""
        return self._outputs(self.head(pooled))

    def _outputs(self, out: Tensor) -> dict[str, Tensor]:
        """The head's raw ``(B, 1 | 2 | 4 | 5)`` output → log-volume, volume (semi-axes, the error's scale) around
        the priors."""
        # exp of the small residual times the prior (not exp of the summed log): one float32 rounding of a
        # log near 5 would already move a 300 cm³ volume by 1e-4 cm³
        log_volume = out[:, 0] + self.log_volume_prior
        result = {"log_volume": log_volume, "volume": torch.exp(out[:, 0]) * (math.exp(self.log_volume_prior) * 1e-6)}
        if self.semiaxes_head:
            result["log_semiaxes"] = out[:, 1:4] + self.log_axis_prior
            result["semiaxes"] = torch.exp(out[:, 1:4]) * (math.exp(self.log_axis_prior) * 1e-2)
        if self.uncertainty_head:  # around a 10 % scale; bounded so that an outlier crop cannot make the NLL explode
            result["log_volume_scale"] = (out[:, -1] + LOG_SCALE_PRIOR).clamp(LOG_SCALE_MIN, LOG_SCALE_MAX)
        return result

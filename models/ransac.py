"""The hard fitter (`models.fitter.RansacFitter`, numpy) behind the batched torch call of the other fitters.

``RansacEllipsoid(**settings)(points, mask, generator=..., seeds=...)`` takes a padded ``(B, N, 3)`` batch as
`models.lsq` and `models.soft_ransac` do and returns an `EllipsoidFit`. Each crop is fitted on its own, from its
own seed (``seeds``, or one drawn per crop from ``generator``), so a crop's fit never depends on the rest of the
batch. There is no torch fitter to keep in step: the algorithm lives in `models.fitter` only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields

import numpy as np
import torch
from torch import Tensor

from greenhouse_vision.models.ellipsoid import EllipsoidFit, check_points
from greenhouse_vision.models.fitter import CLASSIC, FRUIT_SEMIAXES, FitterSettings, RansacFitter, metric_quadric
from greenhouse_vision.models.registry import register_model

__all__ = ["CLASSIC", "FRUIT_SEMIAXES", "RansacEllipsoid"]


@register_model("ransac", kind="fitter")
class RansacEllipsoid:
    """The hard fitter on padded torch batches. Keyword arguments are `FitterSettings`' (``settings`` may hold
    them instead, as a mapping or a `FitterSettings`)."""

    def __init__(self, settings: FitterSettings | Mapping | None = None, **overrides):
        self.fitter = RansacFitter(settings, **overrides)

    @property
    def settings(self) -> FitterSettings:
        return self.fitter.settings

    def __getattr__(self, name: str):
        """A setting (``fitter.threshold``), as `RansacFitter` reads it."""
        fitter = self.__dict__.get("fitter")
        if fitter is None:
            raise AttributeError(name)
        return getattr(fitter, name)

    def __repr__(self) -> str:
        return repr(self.fitter).replace("RansacFitter", "RansacEllipsoid", 1)

    def forward(
        self,
        points: Tensor,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
        seeds: Tensor | None = None,
    ) -> EllipsoidFit:
        """Fit one ellipsoid per cloud.

        Args:
            points: ``(B, N, 3)`` metres; NaN/inf points are dropped and counted.
            mask: ``(B, N)`` bool, True for real points (padding is False).
            generator: draws each cloud's seed where ``seeds`` is not given; same seed, same fit.
            seeds: ``(B,)`` int64, one seed per cloud: then a cloud's fit depends on its own seed and points only.

        Returns:
            `EllipsoidFit` in the points' dtype, with ``status`` (`FIT_STATUS`) saying why where nothing was found.
        """
        mask = check_points(points, mask, 3)
        batch, count = mask.shape
        if seeds is None:
            seeds = torch.randint(0, 2**62, (batch,), generator=generator)
        if len(seeds) != batch:
            raise ValueError(f"seeds must have one entry per cloud ({batch}), got {len(seeds)}")
        clouds = points.detach().to("cpu", torch.float64)
        keep = mask.cpu()
        fits = [self.fitter.fit(clouds[i, keep[i]].numpy(), int(seeds[i])) for i in range(batch)]
        inliers = torch.zeros(batch, count, dtype=torch.bool)
        for i, fit in enumerate(fits):
            inliers[i, keep[i]] = torch.from_numpy(fit.inliers)
        stack = lambda key: torch.from_numpy(np.stack([np.asarray(getattr(f, key), dtype=np.float64) for f in fits]))
        quadrics = [metric_quadric(f.center, f.semiaxes, f.rotation) if f.found else np.full(10, np.nan) for f in fits]
        fit = EllipsoidFit(
            center=stack("center").reshape(batch, 3),
            semiaxes=stack("semiaxes").reshape(batch, 3),
            rotation=stack("rotation").reshape(batch, 3, 3),
            volume=stack("volume").reshape(batch),
            coefficients=torch.from_numpy(np.stack(quadrics)).reshape(batch, 10),
            inliers=inliers,
            num_inliers=inliers.sum(1),
            num_hypotheses=torch.tensor([f.num_hypotheses for f in fits], dtype=torch.long),
            num_valid_hypotheses=torch.tensor([f.num_valid_hypotheses for f in fits], dtype=torch.long),
            num_dropped_points=torch.tensor([f.num_dropped_points for f in fits], dtype=torch.long),
            found=torch.tensor([f.found for f in fits], dtype=torch.bool),
            status=torch.tensor([f.status for f in fits], dtype=torch.long),
        )
        fit = fit.to(points.dtype)
        if points.device.type != "cpu":  # the fit where its points are
            fit = EllipsoidFit(**{f.name: _moved(getattr(fit, f.name), points.device) for f in fields(fit)})
        return fit

    __call__ = forward


def _moved(value, device):
    return value.to(device) if isinstance(value, Tensor) else value

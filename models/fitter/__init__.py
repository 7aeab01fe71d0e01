"""The hard ellipsoid fitter, in numpy: one implementation for the robot, evaluation, prediction and the teacher.

Imports numpy only (no torch), so the torch-free runtime runs it. `FitterSettings` holds its settings;
`RansacFitter(settings).fit(points, seed)` fits one crop, `fit_many(crops, seed)` many, each with its own seed.
`models.ransac.RansacEllipsoid` puts it behind the batched torch call of the other fitters.
"""

from greenhouse_vision.models.fitter.algebra import metric_quadric
from greenhouse_vision.models.fitter.edges import edge_points
from greenhouse_vision.models.fitter.pool import FitterPool
from greenhouse_vision.models.fitter.ransac import RESTART_STRIDE, RansacFitter
from greenhouse_vision.models.fitter.result import FIT_STATUS, Fit, crop_seed
from greenhouse_vision.models.fitter.scoring import crop_window, silhouette_widths
from greenhouse_vision.models.fitter.segment import central_components, even_subset
from greenhouse_vision.models.fitter.settings import CLASSIC, DEFAULTS, FRUIT_SEMIAXES, FitterSettings
from greenhouse_vision.models.fitter.soft import SoftFitNumpy, SoftRansacNumpy

__all__ = [
    "CLASSIC",
    "DEFAULTS",
    "FIT_STATUS",
    "FRUIT_SEMIAXES",
    "RESTART_STRIDE",
    "Fit",
    "FitterPool",
    "FitterSettings",
    "RansacFitter",
    "SoftFitNumpy",
    "SoftRansacNumpy",
    "central_components",
    "crop_seed",
    "crop_window",
    "edge_points",
    "even_subset",
    "metric_quadric",
    "silhouette_widths",
]

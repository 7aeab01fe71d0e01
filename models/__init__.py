"""Models: ellipsoid fitters (RANSAC, least squares) and, later, learned regressors and classifiers.

Importing the package registers every model; build one with ``build_model(name, **kwargs)``.
"""

from greenhouse_vision.models import classifiers, hybrid, lsq, pointnet2, ransac, soft_ransac  # noqa: E402,F401  (registration side effects)
from greenhouse_vision.models.ellipsoid import EllipsoidFit
from greenhouse_vision.models.registry import build_model, list_models, model_kind, register_model

__all__ = ["EllipsoidFit", "build_model", "list_models", "model_kind", "register_model"]

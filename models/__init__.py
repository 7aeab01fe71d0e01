"""Models: the ellipsoid fitters (the hard one in numpy, `models.fitter`; least squares and the differentiable one in
torch), the learned regressors and the classifiers.

Importing this package imports no torch (the robot's torch-free runtime runs `models.fitter` from here); the
registry imports the registered models on its first use: build one with ``build_model(name, **kwargs)``.
"""

from greenhouse_vision.models.registry import build_model, list_models, model_kind, register_model

__all__ = ["EllipsoidFit", "build_model", "list_models", "model_kind", "register_model"]


def __getattr__(name: str):
    if name == "EllipsoidFit":  # torch: imported on first use
        from greenhouse_vision.models.ellipsoid import EllipsoidFit

        return EllipsoidFit
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

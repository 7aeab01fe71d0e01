"""greenhouse-vision: fruit volume from RealSense point clouds and powdery-mildew detection for a greenhouse robot.

The installed package holds ``greenhouse_vision.models`` (ops, fitters, networks; a registry),
``greenhouse_vision.datasets`` (crops, RGB-D ingestion, synthetic generators, leaf images),
``greenhouse_vision.trainers`` (Lightning tasks, the task table, evaluation), ``greenhouse_vision.export`` (ONNX
export, the torch-free runtime, the benchmark harness) and ``greenhouse_vision.configs`` (the shipped configs).

Importing this package imports nothing heavy: the robot's runtime must load without torch.
"""

from __future__ import annotations

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("greenhouse-vision")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__", "load"]


def load(model, **kwargs):
    """A model to ``predict`` with: a ``.ckpt`` (torch), an ``.onnx`` (torch-free) or a registered fitter's name;
    see `greenhouse_vision.api`."""
    from greenhouse_vision.api import load as _load

    return _load(model, **kwargs)

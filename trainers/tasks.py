"""The task table: one row per task, serving training, evaluation, export, benchmarking and prediction.

Each task module (`trainers.volume`, `trainers.mildew`) exposes ``CONFIG`` (its config schema),
``build(config) -> (LightningModule, DataModule)``, ``load(checkpoint, path, **overrides) -> TrainedModel`` and
``untrained(config) -> TrainedModel``. `load_model` reads a checkpoint once and dispatches through the table; it
is all that export, bench, evaluation and prediction call (cf. ultralytics' ``task_map``).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np
from torch import nn

from greenhouse_vision.trainers.checkpoints import checkpoint_task, read_checkpoint
from greenhouse_vision.trainers.config import ConfigError

__all__ = ["TASKS", "TrainedModel", "build_untrained", "load_model", "task_module"]

# task name → module defining CONFIG, build, load and untrained
TASKS = {"volume": "greenhouse_vision.trainers.volume", "mildew": "greenhouse_vision.trainers.mildew"}


@dataclass
class TrainedModel:
    """A network as a task module loaded it, with what inference needs to feed it.

    Attributes:
        task: the task's name (a key of `TASKS`).
        network: the ``nn.Module`` in eval mode.
        hparams: the checkpoint's hyper-parameters (``config``, ``model``; a classifier's ``image_size``,
            ``class_names``, ``mean``, ``std`` and validation-chosen ``decision_threshold``).
        source: the checkpoint or config it came from.
        trained: False for an architecture built from a config with random weights.
        run_feeds: ``feeds → outputs``: the network on the numpy inputs the ONNX runtime would feed its graph
            (``points``/``mask`` or ``image``), for torch-vs-runtime comparisons.
        calibration: a regressor's interval calibration stored in its checkpoint by training (a
            `greenhouse_vision.uncertainty.Calibration` as a dict), or None.
    """

    task: str
    network: nn.Module
    hparams: dict
    source: str
    trained: bool = True
    run_feeds: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] = field(default=None, repr=False)
    calibration: dict | None = field(default=None, repr=False)


def task_module(task: str) -> ModuleType:
    """The module of ``task``; unknown names raise ConfigError listing the valid tasks."""
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; valid tasks: {sorted(TASKS)}")
    return importlib.import_module(TASKS[task])


def load_model(path: str | Path, task: str | None = None, **overrides) -> TrainedModel:
    """A trained model from one of our checkpoints, whatever its task.

    Args:
        path: a ``.ckpt`` written by ``gv-train``.
        task: when given, a checkpoint of another task is refused with a clear error.
        overrides: inference-only settings the task accepts (the regressor's ``test_rotations``); None is ignored.
    """
    checkpoint = read_checkpoint(path)
    found = checkpoint_task(checkpoint)
    if task is not None and found != task:
        raise ValueError(f"{path} holds a {found!r} model, not a {task!r} one")
    module = task_module(found)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    accepted = sorted(set(inspect.signature(module.load).parameters) - {"checkpoint", "path"})
    unknown = sorted(set(overrides) - set(accepted))
    if unknown:
        raise ValueError(f"{path}: a {found!r} model takes no {', '.join(unknown)} (valid overrides: {accepted})")
    return module.load(checkpoint, path, **overrides)


def build_untrained(config) -> TrainedModel:
    """The network a resolved training config builds (random weights unless ``model.checkpoint_path``)."""
    return task_module(config.task).untrained(config)

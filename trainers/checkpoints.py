"""Reading our Lightning checkpoints back: clear errors for missing, corrupt or foreign files."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import torch

from greenhouse_vision.models.checkpoint import clean_state_dict, read_state

__all__ = [
    "package_version",
    "read_checkpoint",
    "checkpoint_task",
    "model_state_dict",
    "check_same_model",
    "store_calibration",
]


def package_version() -> str:
    try:
        return metadata.version("greenhouse-vision")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def read_checkpoint(path: str | Path) -> dict:
    """Load one of our checkpoints on CPU; missing, unreadable or non-greenhouse-vision files raise a clear error."""
    checkpoint = read_state(path)
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"{path} is not a Lightning checkpoint (no 'state_dict')")
    hparams = checkpoint.get("hyper_parameters") or {}
    if "model" not in hparams or "task" not in hparams:
        raise ValueError(f"{path} was not written by greenhouse-vision's train.py (no task/model hyper-parameters)")
    return checkpoint


def checkpoint_task(checkpoint: dict) -> str:
    return checkpoint["hyper_parameters"]["task"]


def model_state_dict(checkpoint: dict) -> dict[str, torch.Tensor]:
    """The network's weights (the task module's ``model.`` prefix removed)."""
    return clean_state_dict(checkpoint)


# model arguments that change inference only (not the weights): a checkpoint may differ in them
INFERENCE_ONLY_ARGS = ("test_rotations",)


def check_same_model(saved: dict, wanted: dict, path: str | Path) -> None:
    """Raise ValueError when a checkpoint's model config differs from ``wanted`` in name, preset or arguments
    (other than `INFERENCE_ONLY_ARGS`)."""
    weights = lambda model: {
        **model,
        "args": {k: v for k, v in (model.get("args") or {}).items() if k not in INFERENCE_ONLY_ARGS},
    }
    saved, wanted = weights(saved), weights(wanted)
    differences = [
        f"{key}: checkpoint {saved.get(key)!r}, config {wanted.get(key)!r}"
        for key in ("name", "preset", "args")
        if saved.get(key) != wanted.get(key)
    ]
    if differences:
        raise ValueError(f"checkpoint {path} holds a different model ({'; '.join(differences)})")


def store_calibration(path: str | Path, calibration) -> None:
    """Write ``calibration`` (a `greenhouse_vision.uncertainty.Calibration`) into the checkpoint at ``path`` under
    ``"calibration"`` (atomically: a half-written checkpoint never replaces a good one). Loading the checkpoint
    (``load(ckpt)``, ``gv-export onnx --ckpt``) then gives intervals without a separate file."""
    import os

    path = Path(path)
    checkpoint = read_checkpoint(path)
    checkpoint["calibration"] = calibration.to_dict()
    partial = path.with_name(path.name + ".partial")
    torch.save(checkpoint, partial)
    os.replace(partial, path)

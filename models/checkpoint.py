"""Reading weights back: the one place that opens checkpoint files (cf. timm's ``_helpers.load_checkpoint``).

`read_state` opens any PyTorch file safely (``weights_only``) with clear errors; `clean_state_dict` unwraps the
usual containers (``state_dict`` / ``model`` keys, our Lightning checkpoints' ``model.`` prefix); `load_weights`
puts them into a module and says what does not fit.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

__all__ = ["clean_state_dict", "load_weights", "read_state"]


def read_state(path: str | Path, what: str = "checkpoint"):
    """``torch.load(path, weights_only=True)`` on CPU; a missing or unreadable file raises a clear error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any loader failure means the file is not a usable checkpoint
        raise ValueError(f"{path} is not a readable PyTorch checkpoint ({type(error).__name__}: {error})") from error


def clean_state_dict(state) -> dict[str, torch.Tensor]:
    """The network's weights from a plain state dict, a dict holding one under ``state_dict`` or ``model``, or one
    of our Lightning checkpoints (whose task module keeps the network under the ``model.`` prefix)."""
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"expected a state dict, got {type(state).__name__}")
    if any(k.startswith("model.") for k in state):
        state = {k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")}
    return state


def load_weights(model: nn.Module, checkpoint_path: str | Path) -> nn.Module:
    """Load a user's weights into ``model``; missing files and mismatched keys give a clear error."""
    state = clean_state_dict(read_state(checkpoint_path, what="checkpoint_path"))
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise ValueError(f"{checkpoint_path}: weights do not fit {type(model).__name__}: {error}") from error
    return model

"""The configs and weights shipped with the package, found by name from any folder (torch-free).

``find_config("volume/pointnet2")``, ``find_config("volume/pointnet2.yaml")`` and a path to an existing file all
work; a name that matches nothing raises ``FileNotFoundError`` listing the shipped configs and the closest ones.
``shipped("pointnet2", "onnx")`` is a shipped model's file (``weights/``: made by ``make weights``, with its card).
"""

from __future__ import annotations

import difflib
import importlib.util
from pathlib import Path

__all__ = [
    "SHIPPED_CALIBRATION",
    "SHIPPED_MODELS",
    "calibration_file",
    "config_dir",
    "file_sha256",
    "find_config",
    "list_configs",
    "shipped",
    "weights_dir",
]

SHIPPED_CALIBRATION = "shipped"  # what --calibration / calibration= take for the shipped calibration file

SHIPPED_MODELS = ("pointnet2",)  # trained models that ship as package data (weights/, `make weights`)
_SHIPPED_FILES = {"ckpt": "{}.ckpt", "onnx": "{}.onnx", "calibration": "calibration.json", "card": "MODEL_CARD.md"}


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, hex: a trained model's identity (a checkpoint's, recorded by its ONNX export
    and by the calibrations made with it)."""
    import hashlib

    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def config_dir() -> Path:
    """The folder of the shipped configs (``configs/`` of the source tree, or inside the installed package)."""
    spec = importlib.util.find_spec("greenhouse_vision.configs")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("greenhouse_vision.configs is not installed (a broken install?)")
    return Path(next(iter(spec.submodule_search_locations)))


def list_configs(group: str | None = None) -> list[str]:
    """Shipped config names (``volume/pointnet2``, ``profiles/robot_laptop``...), optionally one group's."""
    root = config_dir()
    names = sorted(p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.yaml"))
    return [n for n in names if group is None or n.startswith(f"{group}/")]


def find_config(name: str | Path, group: str | None = None) -> Path:
    """A config file: ``name`` as an existing path, else a shipped config's name with or without ``.yaml``
    (``configs/`` in front is allowed, so the repository's relative paths work from any folder). ``group``
    (``volume``, ``mildew``, ``fit``, ``profiles``) lets a bare name like ``robot_laptop`` resolve."""
    path = Path(name)
    if path.is_file():
        return path
    key = path.as_posix().removesuffix(".yaml").removeprefix("configs/").removeprefix("./configs/")
    candidates = [key] + ([f"{group}/{key}"] if group and not key.startswith(f"{group}/") else [])
    root = config_dir()
    for candidate in candidates:
        found = root / f"{candidate}.yaml"
        if found.is_file():
            return found
    shipped = list_configs()
    close = difflib.get_close_matches(candidates[-1], shipped, n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise FileNotFoundError(f"config {str(name)!r} is neither a file nor a shipped config{hint} (shipped: {shipped})")


def weights_dir() -> Path:
    """The folder of the shipped weights, their calibration and model card (``greenhouse_vision/weights``)."""
    return Path(__file__).resolve().parent / "weights"


def shipped(name: str, kind: str) -> Path:
    """A shipped model's file: ``kind`` ``"ckpt"`` (torch), ``"onnx"`` (the torch-free runtime), ``"calibration"``
    (the calibration file of its ensemble with the fitter) or ``"card"`` (its model card).

    Raises:
        ValueError: an unknown name or kind. FileNotFoundError: a name that ships, whose file is missing (a source
            tree where ``make weights`` has not run, or a broken install).
    """
    if name not in SHIPPED_MODELS:
        raise ValueError(f"no shipped model {name!r}; shipped: {list(SHIPPED_MODELS)}")
    if kind not in _SHIPPED_FILES:
        raise ValueError(f"unknown shipped file kind {kind!r}; valid: {list(_SHIPPED_FILES)}")
    path = weights_dir() / _SHIPPED_FILES[kind].format(name)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: `make weights` makes the shipped {name} files")
    return path


def calibration_file(path: str | Path) -> Path:
    """A calibration file's path: ``"shipped"`` (`SHIPPED_CALIBRATION`, where no such file exists) is the shipped
    calibration of the fitter and the shipped regressor; anything else is itself."""
    if str(path) == SHIPPED_CALIBRATION and not Path(path).exists():
        return shipped(SHIPPED_MODELS[0], "calibration")
    return Path(path)

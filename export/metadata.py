"""The metadata our ONNX files carry (``metadata_props``), read without torch or the onnx package.

Every value is a string; structured values are JSON. Keys:

==================  ==========================================================================================
``greenhouse_vision``  schema version (its presence marks a file as ours)
``task``            ``volume`` (point-cloud regressor) or ``mildew`` (image classifier)
``inputs``          ``[{"name", "shape", "dtype"}]``, symbolic dimensions as strings (``"B"``, ``"N"``)
``outputs``         same, for the outputs
``preprocessing``   volume: ``num_points``, ``min_points``, ``max_points``, ``centring``, ``subsample``,
                    ``padding`` (``repeat`` or ``mask``, see `preprocess.pad_crops`), ``test_rotations``;
                    mildew: ``image_size``, ``resize`` (``letterbox``, ``stretch`` or ``centre_crop``; files
                    from before the mode: centre-crop), ``color``, ``scale``, ``mean``, ``std``, ``layout``
``class_names``     mildew: the two class names, index order; volume: ``[]``
``units``           e.g. ``{"points": "m", "volume": "m^3", "semiaxes": "m"}``
``decision_threshold``  mildew: P(mildew) threshold chosen on validation
``model``           the model section of the training config (name, preset, args)
``trained``         ``true``, or ``false`` for an architecture exported from a config (timing only)
``source``          the checkpoint or config it came from
``package_version`` greenhouse-vision version that exported it
``config_digest``   short hash of the resolved training config
``calibration``     volume, optional: a `greenhouse_vision.uncertainty.Calibration` (``gv-export --calibration``)
==================  ==========================================================================================
"""

from __future__ import annotations

import json

__all__ = ["SCHEMA_KEY", "SCHEMA_VERSION", "TASKS", "encode", "decode", "MetadataError"]

SCHEMA_KEY = "greenhouse_vision"
SCHEMA_VERSION = "1"
TASKS = ("volume", "mildew")
_JSON_KEYS = (
    "inputs",
    "outputs",
    "preprocessing",
    "class_names",
    "units",
    "model",
    "trained",
    "decision_threshold",
    "hybrid",
    "calibration",
)
_REQUIRED = ("task", "inputs", "outputs", "preprocessing", "units", "package_version", "config_digest")


class MetadataError(ValueError):
    """An ONNX file without (complete) greenhouse-vision metadata."""


def encode(metadata: dict) -> dict[str, str]:
    """Python values → the string map stored in ``metadata_props``."""
    out = {SCHEMA_KEY: SCHEMA_VERSION}
    for key, value in metadata.items():
        out[key] = json.dumps(value) if key in _JSON_KEYS else str(value)
    return out


def decode(props: dict[str, str], where: str = "model") -> dict:
    """The string map of an ONNX file → Python values; files that are not ours raise `MetadataError`."""
    if SCHEMA_KEY not in props:
        raise MetadataError(
            f"{where} has no greenhouse-vision metadata (found keys {sorted(props) or 'none'}); "
            "export it with `gv-export onnx --ckpt RUN/checkpoints/best.ckpt --out model.onnx`"
        )
    missing = [key for key in _REQUIRED if key not in props]
    if missing:
        raise MetadataError(f"{where}: greenhouse-vision metadata lacks {missing}")
    out = {}
    for key, value in props.items():
        if key in _JSON_KEYS:
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError as error:
                raise MetadataError(f"{where}: metadata {key!r} is not valid JSON: {error}") from error
        else:
            out[key] = value
    if out["task"] not in TASKS:
        raise MetadataError(f"{where}: unknown task {out['task']!r}; valid tasks: {list(TASKS)}")
    return out

"""The robot's runtime: our ONNX files on onnxruntime with numpy and OpenCV, no torch.

Preprocessing is read from the file's metadata (written by ``gv-export onnx``), so it is the one the
model was trained with::

    from greenhouse_vision.export.runtime import MildewClassifier, VolumeEstimator

    volumes_m3 = VolumeEstimator("pointnet2.onnx").predict([crop_a, crop_b])   # (N_i, 3) metres each
    p_mildew = MildewClassifier("mobilenetv3_small.onnx").predict(["leaf.jpg", rgb_array])

Providers: CUDA first when onnxruntime has it, then CPU; `provider` says which one runs. Asking for CUDA where
it is absent falls back to CPU with a warning (never silently). To deploy, copy the ``export/`` folder and
install ``numpy onnxruntime-gpu opencv-python-headless`` (``onnxruntime`` on CPU-only machines).
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime

from greenhouse_vision.domain import crop_domain
from greenhouse_vision.export.metadata import decode
from greenhouse_vision.models.fitter import SoftRansacNumpy
from greenhouse_vision.preprocess import (
    MIN_POINTS,
    check_points,
    normalise_images,
    pad_crops,
    padding_problem,
    read_image,
    resize_image,
    resize_mode,
    units_problem,
)
from greenhouse_vision.uncertainty import Calibration, feature_table, regressor_features
from greenhouse_vision.uncertainty import intervals as calibrated_intervals

__all__ = ["PROVIDERS", "OnnxModel", "VolumeEstimator", "MildewClassifier", "UnitsWarning", "load", "create_session"]

PROVIDERS = {"cuda": "CUDAExecutionProvider", "cpu": "CPUExecutionProvider"}


def create_session(
    path: str | Path, providers: Sequence[str] | None = None, threads: int | None = None
) -> onnxruntime.InferenceSession:
    """An onnxruntime session on the first available of ``providers`` (``"cuda"``, ``"cpu"``; default both).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not an ONNX model, an unknown provider name, or ``threads`` < 1.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX model {path} does not exist")
    wanted = list(providers or ("cuda", "cpu"))
    unknown = [p for p in wanted if p not in PROVIDERS]
    if unknown:
        raise ValueError(f"unknown providers {unknown}; valid providers: {list(PROVIDERS)}")
    available = onnxruntime.get_available_providers()
    chosen = [PROVIDERS[p] for p in wanted if PROVIDERS[p] in available]
    if "cuda" in wanted and PROVIDERS["cuda"] not in available and providers is not None:
        warnings.warn(
            f"CUDA was asked for but this onnxruntime has only {available}; running on CPU "
            "(install onnxruntime-gpu with a matching CUDA for the GPU)",
            RuntimeWarning,
            stacklevel=_outside_stacklevel(),
        )
    if PROVIDERS["cpu"] not in chosen:
        chosen.append(PROVIDERS["cpu"])
    options = onnxruntime.SessionOptions()
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads must be ≥ 1, got {threads}")
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    options.log_severity_level = 3  # onnxruntime's own warnings (e.g. about CUDA libraries) are reported by us
    try:
        return onnxruntime.InferenceSession(str(path), options, providers=chosen)
    except Exception as error:  # noqa: BLE001 - onnxruntime raises several types for a file it cannot parse
        raise ValueError(f"{path} is not a loadable ONNX model ({type(error).__name__}: {error})") from error


class OnnxModel:
    """One of our ONNX files on onnxruntime: its session, metadata and the provider actually used.

    Args:
        path: the ``.onnx`` file.
        providers: ``("cuda", "cpu")`` by default: CUDA when available, else CPU.
        threads: onnxruntime's intra-op thread count (default: onnxruntime's choice, all cores).
    """

    task: str | None = None

    def __init__(self, path: str | Path, providers: Sequence[str] | None = None, threads: int | None = None):
        self.path = Path(path)
        self.session = create_session(self.path, providers, threads)
        self.metadata = decode(self.session.get_modelmeta().custom_metadata_map, where=str(self.path))
        if self.task is not None and self.metadata["task"] != self.task:
            raise ValueError(
                f"{self.path} holds a {self.metadata['task']!r} model; use "
                f"{_CLASSES[self.metadata['task']].__name__} for it (or export.runtime.load)"
            )
        self.threads = threads
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    @property
    def provider(self) -> str:
        """The execution provider onnxruntime put first, e.g. ``CPUExecutionProvider``."""
        return self.session.get_providers()[0]

    @property
    def trained(self) -> bool:
        return bool(self.metadata.get("trained", True))

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Raw session call: named inputs → named outputs."""
        return dict(zip(self.output_names, self.session.run(self.output_names, feeds)))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, provider={self.provider!r})"


class VolumeEstimator(OnnxModel):
    """Fruit volume (m³) from point-cloud crops.

    Args:
        path, providers, threads: as `OnnxModel`.
        seed: with each crop's own points, seeds the random subset taken of a crop larger than the network's
            ``num_points`` (the same crop, the same subset, in any call); and the hybrid's minimal samples.
        batch_size: crops per session call.
    """

    task = "volume"

    def __init__(self, path, providers=None, threads=None, seed: int = 0, batch_size: int = 64):
        super().__init__(path, providers, threads)
        self.num_points = self.metadata["preprocessing"].get("num_points")
        # "repeat": small crops evenly repeated up to num_points; "mask" (and files from before the key): padded
        self.padding = "repeat" if self.metadata["preprocessing"].get("padding") == "repeat" else "mask"
        self.seed = seed  # each crop's subset from its own points and this (`preprocess.crop_permutation`)
        self.rng = np.random.default_rng(seed)  # the hybrid's minimal samples
        self.batch_size = batch_size
        calibration = self.metadata.get("calibration")  # gv-export --calibration: error bars on the robot
        self.calibration = Calibration.from_dict(calibration) if calibration else None
        hybrid = self.metadata.get("hybrid")
        # the hybrid model: its graph runs twice around the differentiable RANSAC's forward pass in numpy
        self.fitter = SoftRansacNumpy(hybrid["fitter"]) if hybrid else None

    def prepare(self, points, mask=None) -> dict[str, np.ndarray]:
        """Crops → the model's feeds (``points``, ``mask``), checked and padded; see `predict`."""
        return self._feeds(_as_crops(points, mask))

    def _feeds(self, crops: list[np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(("points", "mask"), pad_crops(crops, self.num_points, self.seed, self.padding)))

    def infer(self, feeds: dict[str, np.ndarray], subsets: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Run the model on `prepare`'s feeds: one session call, or for a hybrid model two around its fitter.

        ``subsets (B, H, 9)`` fixes the hybrid's minimal samples (to reproduce a torch run); by default they are
        drawn from the estimator's seeded generator. A hybrid's ``semiaxes`` are its fit's (NaN without one).
        """
        if self.fitter is None:
            return self.run(feeds)
        batch = len(feeds["points"])
        zeros = np.zeros(batch, np.float32)
        head = {
            "head_features": np.zeros((batch, 64), np.float32),
            "head_regression_log_volume": zeros,
            "num_valid": zeros,
            "fit_volume": zeros,
            "fit_volume_std": zeros,
            "fit_semiaxes": np.full((batch, 3), 0.01, np.float32),
            "fit_num_inliers": zeros,
            "fit_found": np.zeros(batch, bool),
        }
        first = self.run({**feeds, **head})  # the network on the crops
        fit = self.fitter.fit(
            feeds["points"], feeds["mask"], first["point_weights"], first["threshold"], self.rng, subsets
        )
        head = {
            "head_features": first["features"],
            "head_regression_log_volume": first["regression_log_volume"],
            "num_valid": feeds["mask"].sum(1).astype(np.float32),
            "fit_volume": fit.volume.astype(np.float32),
            "fit_volume_std": fit.volume_std.astype(np.float32),
            "fit_semiaxes": np.nan_to_num(fit.semiaxes, nan=0.01).astype(np.float32),
            "fit_num_inliers": fit.num_inliers.astype(np.float32),
            "fit_found": fit.found,
        }
        placeholder = {
            "points": np.zeros((batch, MIN_POINTS, 3), np.float32),
            "mask": np.ones((batch, MIN_POINTS), bool),
        }
        second = self.run({**placeholder, **head})  # the head, with a 9-point placeholder for the network
        with np.errstate(divide="ignore", invalid="ignore"):
            fit_log = np.where(fit.found, np.log(np.maximum(fit.volume, 1e-30) * 1e6), np.nan)
        return {
            "volume": second["volume"],
            "semiaxes": fit.semiaxes,
            "point_weights": first["point_weights"],
            "fit_log_volume": fit_log,  # the hybrid's uncertainty features: its fit and its regression
            "aux_log_volume": first["regression_log_volume"],
        }

    def predict(self, points, mask=None, return_semiaxes: bool = False):
        """Volumes of fruit crops.

        Args:
            points: one crop ``(N, 3)``, a padded batch ``(B, N, 3)`` (with ``mask (B, N)``), or a list of
                crops: ``(N_i, 3)`` arrays, crop ``.npz`` paths or dicts with ``points``; metres, camera frame.
            mask: ``(B, N)`` bool valid points of a padded batch.
            return_semiaxes: also return ``(B, 3)`` semi-axes in metres (models with that head).

        Returns:
            ``(B,)`` float64 volumes in m³ (a one-crop input gives ``(1,)``), and the semi-axes if asked.
        """
        out = self.outputs(points, mask)
        if not return_semiaxes:
            return out["volume"]
        if "semiaxes" not in out:
            raise ValueError(f"{self.path} has no semi-axis output")
        return out["volume"], out["semiaxes"]

    def intervals(self, points, mask=None) -> dict[str, np.ndarray]:
        """`predict` with the file's calibration: per crop ``volume`` (m³, the model's), ``calibrated`` (the
        bias-corrected volume), ``std`` (its std) and ``lower`` / ``upper`` (the 90 % interval), all m³, widened
        outside the calibration's domain, and ``outside``: per crop why it lies outside (empty inside)."""
        if self.calibration is None:
            raise ValueError(f"{self.path} carries no calibration: export it with gv-export onnx --calibration FILE")
        crops = _as_crops(points, mask)
        out = self.outputs(crops)
        domain = feature_table([crop_domain(c) for c in crops]) if self.calibration.domain else None
        features = feature_table(regressor_features(crops, out))
        bounds = calibrated_intervals(self.calibration, out["volume"], features, domain)
        return {"volume": out["volume"]} | {k: bounds[k] for k in ("calibrated", "std", "lower", "upper", "outside")}

    def outputs(self, points, mask=None) -> dict[str, np.ndarray]:
        """`predict`'s crops → every output of `infer`, in batches, as float64 arrays (``volume`` in m³; a hybrid's
        ``fit_log_volume`` / ``aux_log_volume`` too, its uncertainty features)."""
        if "colors" in self.input_names:
            raise ValueError(f"{self.path} takes point colours; the runtime supports colour-free regressors only")
        crops = _as_crops(points, mask)
        batches = [crops[start : start + self.batch_size] for start in range(0, len(crops), self.batch_size)]
        parts = [self.infer(self._feeds(batch)) for batch in batches]
        keys = [k for k in parts[0] if k != "point_weights"]  # (per point: batches differ in width)
        return {k: np.concatenate([part[k] for part in parts]).astype(np.float64) for k in keys}


class MildewClassifier(OnnxModel):
    """P(powdery mildew) for leaf images.

    Args:
        path, providers, threads: as `OnnxModel`.
        batch_size: images per session call.
    """

    task = "mildew"

    def __init__(self, path, providers=None, threads=None, batch_size: int = 8):
        super().__init__(path, providers, threads)
        self.preprocessing = self.metadata["preprocessing"]
        self.image_size = int(self.preprocessing["image_size"])
        self.resize = resize_mode(self.preprocessing.get("resize"))
        self.class_names = list(self.metadata.get("class_names") or [])
        self.threshold = float(self.metadata.get("decision_threshold", 0.5))
        self.batch_size = batch_size

    def prepare(self, images) -> np.ndarray:
        """Images → the normalised ``(B, 3, S, S)`` float32 batch, exactly as in training."""
        arrays = [_as_rgb(image, i) for i, image in enumerate(_as_list(images))]
        squares = [resize_image(a, self.image_size, self.resize) for a in arrays]
        return normalise_images(squares, self.preprocessing["mean"], self.preprocessing["std"])

    def predict_proba(self, images) -> np.ndarray:
        """``(B, 2)`` class probabilities in ``class_names`` order."""
        items = _as_list(images)
        if not items:
            raise ValueError("no images given")
        out = []
        for start in range(0, len(items), self.batch_size):
            out.append(self.run({"image": self.prepare(items[start : start + self.batch_size])})["probabilities"])
        return np.concatenate(out)

    def predict(self, images) -> np.ndarray:
        """``(B,)`` P(mildew) for image paths or ``(H, W, 3)`` uint8 RGB arrays (one or a list)."""
        return self.predict_proba(images)[:, 1]

    def classify(self, images) -> np.ndarray:
        """``(B,)`` bool: mildew at the decision threshold chosen on validation during training."""
        return self.predict(images) >= self.threshold


_CLASSES = {"volume": VolumeEstimator, "mildew": MildewClassifier}


def load(path: str | Path, **kwargs) -> VolumeEstimator | MildewClassifier:
    """The runtime class matching the file's task; a shipped model's name (``"pointnet2"``) loads its ONNX file."""
    from greenhouse_vision.resources import SHIPPED_MODELS, shipped

    if str(path) in SHIPPED_MODELS and not Path(path).exists():
        path = shipped(str(path), "onnx")
    session = create_session(path, ["cpu"])
    task = decode(session.get_modelmeta().custom_metadata_map, where=str(path))["task"]
    return _CLASSES[task](path, **kwargs)


class UnitsWarning(UserWarning):
    """A crop does not look like metres (e.g. millimetres): its volume would be off by orders of magnitude.
    ``warnings.simplefilter("error", UnitsWarning)`` makes it an error."""


def _as_crops(points, mask=None) -> list[np.ndarray]:
    """Any accepted crop input → a list of checked ``(N_i, 3)`` float32 arrays (a `UnitsWarning` for each crop
    that does not look like metres)."""
    crops = _gather_crops(points, mask)
    for i, crop in enumerate(crops):
        problem = units_problem(crop)
        if problem is not None:
            name = points if isinstance(points, (str, os.PathLike)) else _name_of(points, i)
            warnings.warn(f"{name}: {problem}", UnitsWarning, stacklevel=_outside_stacklevel())
    return crops


def _outside_stacklevel() -> int:
    """The ``stacklevel`` for a warning raised by the caller that names the first line outside greenhouse_vision
    (the user's call, however many of our functions lie between: ``load`` → ``VolumeEstimator`` → …)."""
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_globals.get("__name__", "").startswith("greenhouse_vision"):
        frame, level = frame.f_back, level + 1
    return level


def _name_of(points, index: int) -> str:
    if isinstance(points, Sequence) and not isinstance(points, str) and index < len(points):
        item = points[index]
        if isinstance(item, (str, os.PathLike)):
            return str(item)
    return f"crop {index}"


def _is_number(value) -> bool:
    return np.isscalar(value) and not isinstance(value, (str, bytes))


def _gather_crops(points, mask=None) -> list[np.ndarray]:
    if isinstance(points, (str, os.PathLike)):
        points = [points]
    if isinstance(points, np.ndarray) or (isinstance(points, Sequence) and points and _is_number(_first(points))):
        array = np.asarray(points, dtype=np.float32)
        if array.ndim == 2:
            return [check_points(array, "points")]
        if array.ndim != 3 or array.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, 3) or (B, N, 3), got {array.shape}")
        if mask is None:
            problem = padding_problem(array, "pass mask=(B, N) (True for real points) or a list of crops")
            if problem:
                raise ValueError(problem)
            return [check_points(p, f"crop {i}") for i, p in enumerate(array)]
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != array.shape[:2]:
            raise ValueError(f"mask must have shape {array.shape[:2]} (B, N), got {mask.shape}")
        return [check_points(p[m], f"crop {i}") for i, (p, m) in enumerate(zip(array, mask))]
    if mask is not None:
        raise ValueError("mask applies to a padded (B, N, 3) array, not to a list of crops")
    crops = []
    for i, item in enumerate(points):
        name = f"crop {i}"
        if isinstance(item, (str, os.PathLike)):
            name, item = str(item), _read_crop(item)
        elif isinstance(item, dict):
            item = item["points"]
        crops.append(check_points(item, name))
    if not crops:
        raise ValueError("no crops given")
    return crops


def _first(value):
    while isinstance(value, Sequence) and not isinstance(value, str) and value:
        value = value[0]
    return value


def _read_crop(path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"crop {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            return np.asarray(data["points"])
    except Exception as error:  # noqa: BLE001 - truncated or empty files raise BadZipFile, EOFError, ...
        raise ValueError(
            f"{path} is not a readable crop .npz with 'points' ({type(error).__name__}: {error})"
        ) from error


def _as_list(images) -> list:
    """One image (a path or an ``(H, W, 3)`` array; ``(H, W)`` too, so that a grey image is named as one) or many
    (a list or an ``(B, H, W, 3)`` array) → a list."""
    if isinstance(images, (str, os.PathLike)) or (isinstance(images, np.ndarray) and images.ndim in (2, 3)):
        return [images]
    return list(images)


def _as_rgb(image, index: int) -> np.ndarray:
    if isinstance(image, (str, os.PathLike)):
        if not Path(image).is_file():
            raise FileNotFoundError(f"image {image} does not exist")
        return read_image(image)
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(
            f"image {index} must be (H, W, 3) RGB, got shape {array.shape}; "
            "convert grey or RGBA images to RGB first (e.g. cv2.cvtColor)"
        )
    if array.dtype != np.uint8:
        raise ValueError(f"image {index} must be uint8 RGB (0–255), got {array.dtype}")
    return array

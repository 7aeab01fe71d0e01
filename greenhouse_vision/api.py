"""The Python entry point: ``load`` a model and ``predict`` on paths or arrays, one typed result per item.

    from greenhouse_vision import load

    model = load("runs/volume/pointnet2/latest/checkpoints/best.ckpt")   # or "model.onnx", or "ransac"
    for result in model.predict(["crop_a.npz", "crops/"]):
        print(result.source, result.volume_cm3, result.reason)

``load`` takes a checkpoint written by ``gv-train`` (torch), an ONNX file written by ``gv-export`` (the torch-free
runtime: loading one never imports torch) or the name of a registered fitter (``ransac``, ``soft_ransac``,
``llsq``, ...; no weights needed). ``predict`` takes a path (a file or a folder, searched recursively), a list of
paths, an array (a crop ``(N, 3)`` in metres, a padded batch ``(B, N, 3)``, an RGB image ``(H, W, 3)``) or a list
of arrays, and returns a list of `VolumeResult` or `MildewResult`. An item that cannot be used (unreadable,
fewer than 9 points, no ellipsoid found) gets ``found=False`` and a ``reason``, never an exception that loses the
other items. ``[r.to_dict() for r in results]`` are plain rows for CSV or JSON.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from greenhouse_vision.preprocess import MIN_POINTS, units_problem

__all__ = ["CROP_SUFFIXES", "IMAGE_SUFFIXES", "MildewResult", "Model", "VolumeResult", "load"]

CROP_SUFFIXES = (".npz", ".ply", ".pcd")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
_BATCH = 32


@dataclass
class VolumeResult:
    """One crop's estimate: ``volume_cm3`` and, where the model gives them, ``semiaxes_mm`` (descending);
    ``found=False`` with a ``reason`` when there is none; ``warnings`` (e.g. units) that did not stop it."""

    source: str
    found: bool
    volume_cm3: float | None = None
    semiaxes_mm: list[float] | None = None
    num_points: int = 0
    reason: str | None = None
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        row = asdict(self)
        row["semiaxes_mm"] = None if self.semiaxes_mm is None else " ".join(f"{a:.2f}" for a in self.semiaxes_mm)
        row["warnings"] = "; ".join(self.warnings)
        return row


@dataclass
class MildewResult:
    """One image: ``p_mildew`` and the class at the model's validation-chosen ``threshold``."""

    source: str
    p_mildew: float | None
    mildew: bool | None
    label: str | None
    threshold: float
    reason: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Item:
    source: str
    value: np.ndarray | None
    reason: str | None = None


class Model:
    """What `load` returns: ``task`` (``volume`` or ``mildew``), ``name`` and ``predict``."""

    task: str = "volume"

    def __init__(self, name: str):
        self.name = name

    def predict(self, inputs) -> list[VolumeResult] | list[MildewResult]:
        items = _volume_items(inputs) if self.task == "volume" else _image_items(inputs)
        if not items:
            raise ValueError(f"no {'crops' if self.task == 'volume' else 'images'} found in {_describe(inputs)}")
        return self._predict_volumes(items) if self.task == "volume" else self._predict_images(items)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, task={self.task!r})"

    # -- volume ----------------------------------------------------------------------------------------------
    def _predict_volumes(self, items: list[_Item]) -> list[VolumeResult]:
        results: list[VolumeResult | None] = [None] * len(items)
        usable = []
        for index, item in enumerate(items):
            if item.reason is not None:
                results[index] = VolumeResult(item.source, False, reason=item.reason)
                continue
            points = item.value[np.isfinite(item.value).all(axis=1)]
            dropped = len(item.value) - len(points)
            notes = [f"{dropped} points with NaN/inf dropped"] if dropped else []
            if len(points) < MIN_POINTS:
                reason = f"{len(points)} valid points, fewer than {MIN_POINTS}"
                results[index] = VolumeResult(item.source, False, num_points=len(points), reason=reason, warnings=notes)
                continue
            problem = units_problem(points)
            usable.append((index, points.astype(np.float32), notes + ([problem] if problem else [])))
        for start in range(0, len(usable), _BATCH):
            chunk = usable[start : start + _BATCH]
            volumes, semiaxes, found, *why = self._volumes([points for _, points, _ in chunk])
            reasons = why[0] if why else [None] * len(chunk)
            for (index, points, notes), volume, axes, ok, reason in zip(chunk, volumes, semiaxes, found, reasons):
                ok = bool(ok) and bool(np.isfinite(volume))
                results[index] = VolumeResult(
                    items[index].source,
                    ok,
                    float(volume) * 1e6 if ok else None,
                    [float(a) * 1e3 for a in axes] if ok and axes is not None and np.isfinite(axes).all() else None,
                    len(points),
                    None if ok else (reason or "no valid ellipsoid in this crop"),
                    notes,
                )
        return results

    def _volumes(self, crops: list[np.ndarray]):
        """``(volume m³ (B,), semiaxes m (B, 3) or Nones, found (B,)[, reasons])`` for checked crops; the
        optional fourth is a list of why nothing was found (None where found or unknown)."""
        raise NotImplementedError

    # -- mildew ----------------------------------------------------------------------------------------------
    def _predict_images(self, items: list[_Item]) -> list[MildewResult]:
        results: list[MildewResult | None] = [None] * len(items)
        usable = []
        for index, item in enumerate(items):
            if item.reason is None:
                usable.append(index)
            else:
                results[index] = MildewResult(item.source, None, None, None, self.threshold, item.reason)
        for start in range(0, len(usable), _BATCH):
            chunk = usable[start : start + _BATCH]
            probabilities = self._p_mildew([items[i].value for i in chunk])
            for index, p in zip(chunk, probabilities):
                # in float32, as training chose the threshold (it is one of the validation scores, so p equal to it
                # counts as mildew here exactly as it did there)
                mildew = bool(np.float32(p) >= np.float32(self.threshold))
                label = self.class_names[int(mildew)] if len(self.class_names) == 2 else None
                results[index] = MildewResult(items[index].source, float(p), mildew, label, self.threshold)
        return results

    threshold: float = 0.5
    class_names: Sequence[str] = ()

    def _p_mildew(self, images: list[np.ndarray]) -> np.ndarray:
        raise NotImplementedError


class _OnnxModel(Model):
    """An ONNX file on the torch-free runtime."""

    def __init__(self, path: str | Path, **kwargs):
        from greenhouse_vision.export.runtime import load as load_runtime

        super().__init__(str(path))
        self.runtime = load_runtime(path, **kwargs)
        self.task = self.runtime.metadata["task"]
        if self.task == "mildew":
            self.threshold, self.class_names = self.runtime.threshold, self.runtime.class_names

    def _volumes(self, crops):
        with_axes = "semiaxes" in self.runtime.output_names or self.runtime.fitter is not None
        out = self.runtime.predict(crops, return_semiaxes=with_axes)
        volume, semiaxes = out if with_axes else (out, [None] * len(crops))
        return volume, semiaxes, np.isfinite(volume) & (volume > 0)

    def _p_mildew(self, images):
        return self.runtime.predict(images)


class _CheckpointModel(Model):
    """A checkpoint written by ``gv-train``, in torch (fed exactly as the runtime feeds its ONNX graph)."""

    def __init__(self, path: str | Path, **overrides):
        from greenhouse_vision.trainers.tasks import load_model

        super().__init__(str(path))
        self.trained = load_model(path, **overrides)
        self.task = self.trained.task
        hparams = self.trained.hparams
        if self.task == "mildew":
            self.threshold = float(hparams.get("decision_threshold", 0.5))
            self.class_names = list(hparams.get("class_names") or ())
        self._rng = np.random.default_rng(0)

    def _volumes(self, crops):
        from greenhouse_vision.preprocess import pad_crops

        network = self.trained.network
        num_points, padding = getattr(network, "num_points", None), getattr(network, "padding", "mask")
        points, mask = pad_crops(crops, num_points, self._rng, padding)
        out = self.trained.run_feeds({"points": points, "mask": mask})
        volume = out["volume"].astype(np.float64)
        semiaxes = out.get("semiaxes", [None] * len(crops))
        return volume, semiaxes, np.isfinite(volume) & (volume > 0)

    def _p_mildew(self, images):
        from greenhouse_vision.preprocess import normalise_images, square_resize

        hparams = self.trained.hparams
        squares = [square_resize(image, int(hparams["image_size"])) for image in images]
        feeds = {"image": normalise_images(squares, hparams["mean"], hparams["std"])}
        return self.trained.run_feeds(feeds)["probabilities"][:, 1]


class _FitterModel(Model):
    """A registered ellipsoid fitter: no weights, same results as ``gv-evaluate --methods NAME``."""

    def __init__(self, name: str, seed: int = 0, **kwargs):
        from greenhouse_vision.models import build_model

        super().__init__(name)
        self.fitter = build_model(name, **kwargs)
        self.seed = seed

    def _volumes(self, crops):
        import torch

        from greenhouse_vision.datasets import Crop, collate_crops
        from greenhouse_vision.trainers.evaluation import _takes_seeds, crop_seed

        items = [Crop(points=crop.astype(np.float64)) for crop in crops]
        batch = collate_crops(items, dtype=torch.float64)
        # each crop's own seed, as gv-evaluate gives it: the same fit whatever else is predicted with it
        extra = {"seeds": torch.tensor([crop_seed(c, self.seed) for c in items])} if _takes_seeds(self.fitter) else {}
        with torch.no_grad():
            generator = torch.Generator().manual_seed(self.seed)
            fit = self.fitter(batch["points"], batch["mask"], generator=generator, **extra)
        return fit.volume.numpy(), fit.semiaxes.numpy(), fit.found.numpy(), fit.reasons()


def load(model: str | Path, **kwargs) -> Model:
    """A model to ``predict`` with: a ``.ckpt`` (torch), an ``.onnx`` (torch-free runtime) or a fitter's name.

    Keyword arguments go to the backend: a checkpoint's inference overrides (``test_rotations``), the runtime's
    ``providers`` / ``threads``, or the fitter's settings (``threshold``, ``num_hypotheses``, ``seed``).
    """
    text = str(model)
    suffix = Path(text).suffix.lower()
    if suffix == ".onnx":
        return _OnnxModel(text, **kwargs)
    if suffix in (".ckpt", ".pt", ".pth"):
        return _CheckpointModel(text, **kwargs)
    if Path(text).exists():
        raise ValueError(f"{text}: not a model file (expected a .ckpt from gv-train or an .onnx from gv-export)")
    import difflib

    from greenhouse_vision.models import list_models

    fitters = list_models("fitter")
    if text in fitters:
        return _FitterModel(text, **kwargs)
    close = difflib.get_close_matches(text, fitters, n=2, cutoff=0.6)
    hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
    raise ValueError(
        f"{text!r} is neither a model file (.ckpt, .onnx) nor a registered fitter{hint}; fitters: {fitters}"
    )


# ---- inputs ------------------------------------------------------------------------------------------------


def _describe(inputs) -> str:
    return repr(inputs) if isinstance(inputs, (str, os.PathLike)) else f"the {type(inputs).__name__} given"


def _expand(inputs, suffixes: tuple[str, ...]) -> list:
    """Paths and arrays in order; a folder becomes its files with ``suffixes`` (recursive, sorted)."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    elif isinstance(inputs, np.ndarray):
        return [inputs]
    out = []
    for item in inputs if isinstance(inputs, Iterable) else [inputs]:
        if isinstance(item, (str, os.PathLike)):
            path = Path(item)
            if path.is_dir():
                out += sorted(p for p in path.rglob("*") if p.suffix.lower() in suffixes and p.is_file())
                continue
            out.append(path)
        else:
            out.append(item)
    return out


def _volume_items(inputs) -> list[_Item]:
    if isinstance(inputs, np.ndarray) and inputs.ndim == 3 and inputs.shape[-1] == 3 and inputs.dtype != np.uint8:
        return [_Item(f"crop {i}", np.asarray(crop, np.float64)) for i, crop in enumerate(inputs)]
    items = []
    for index, item in enumerate(_expand(inputs, CROP_SUFFIXES)):
        if isinstance(item, Path):
            items.append(_read_crop_item(item))
            continue
        array = np.asarray(item["points"] if isinstance(item, dict) else item, dtype=np.float64)
        if array.ndim != 2 or array.shape[1] != 3:
            items.append(_Item(f"crop {index}", None, f"points must have shape (N, 3) in metres, got {array.shape}"))
        else:
            items.append(_Item(f"crop {index}", array))
    return items


def _read_crop_item(path: Path) -> _Item:
    if not path.is_file():
        return _Item(str(path), None, "no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                points = np.asarray(data["points"], dtype=np.float64)
        elif suffix in (".ply", ".pcd"):
            try:
                import open3d as o3d
            except ImportError:
                return _Item(str(path), None, "reading .ply/.pcd needs open3d: pip install greenhouse-vision[rgbd]")
            points = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
        else:
            return _Item(str(path), None, f"not a crop file (expected one of {list(CROP_SUFFIXES)})")
    except Exception as error:  # noqa: BLE001 - truncated, empty or foreign files: named, never fatal
        return _Item(str(path), None, f"unreadable ({type(error).__name__}: {error})")
    if points.ndim != 2 or points.shape[1] != 3:
        return _Item(str(path), None, f"'points' must have shape (N, 3), got {points.shape}")
    return _Item(str(path), points)


def _image_items(inputs) -> list[_Item]:
    if isinstance(inputs, np.ndarray) and inputs.ndim == 4:
        inputs = list(inputs)
    items = []
    for index, item in enumerate(_expand(inputs, IMAGE_SUFFIXES)):
        if isinstance(item, Path) and item.suffix.lower() == ".csv":  # a labels.csv (path,label[,group])
            items += [_read_image_item(path) for path in _listed_images(item)]
            continue
        if isinstance(item, Path):
            items.append(_read_image_item(item))
            continue
        array = np.asarray(item)
        if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
            reason = f"expected an (H, W, 3) uint8 RGB image, got {array.dtype} {array.shape}"
            items.append(_Item(f"image {index}", None, reason))
        else:
            items.append(_Item(f"image {index}", array))
    return items


def _listed_images(path: Path) -> list[Path]:
    import csv

    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if "path" not in (reader.fieldnames or []):
            raise ValueError(f"{path}: an image list needs a 'path' column (as in labels.csv: path,label[,group])")
        return [path.parent / row["path"] for row in reader]


def _read_image_item(path: Path) -> _Item:
    from greenhouse_vision.preprocess import read_image

    if not path.is_file():
        return _Item(str(path), None, "no such file")
    try:
        return _Item(str(path), read_image(path))
    except ValueError as error:
        return _Item(str(path), None, str(error))

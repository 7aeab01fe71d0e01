"""Fruit crops on disk (DESIGN format) and the pad-and-mask collate for ragged batches.

A crop dataset is a directory searched recursively for ``.npz`` crops, and ``.ply`` / ``.pcd`` clouds read
through Open3D (ground truth for those from a ``labels.csv`` with ``file,volume_cm3`` beside them).
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "SENSORS",
    "load_crops",
    "Crop",
    "CropError",
    "save_crop",
    "load_crop",
    "find_crops",
    "CropDataset",
    "collate_crops",
]

log = logging.getLogger(__name__)

CROP_SUFFIXES = (".npz", ".ply", ".pcd")
_STRING_KEYS = ("fruit", "object_id", "frame_id", "sensor")
# What kind of depth camera took a crop (`Crop.sensor`): its errors differ, and so does what a fitter should do.
SENSORS = ("stereo", "tof")
_ARRAY_KEYS = ("colors", "center", "semiaxes", "rotation", "inlier", "pixels")


class CropError(ValueError):
    """A crop file that cannot be read or breaks the format; the message names the file."""


@dataclass
class Crop:
    """One fruit observation. ``points (N, 3)`` metres, camera frame; optional ground truth in metres / m³;
    ``pixels (N, 2)`` each point's (u, v) in its depth image when the crop was cut from a capture;
    ``reference_diameter`` (metres): the crop is a reference ball of that diameter, not a fruit (it is fit as a
    sphere and gives the capture's depth scale: `models.fitter.sphere`); ``sensor``: the kind of depth camera, one
    of `SENSORS` (``"stereo"``: active stereo such as the RealSense D4xx; ``"tof"``: time-of-flight such as the
    Azure Kinect or Orbbec Femto, whose edge pixels mix two ranges), None when not known."""

    points: np.ndarray
    colors: np.ndarray | None = None
    volume: float | None = None
    center: np.ndarray | None = None
    semiaxes: np.ndarray | None = None
    rotation: np.ndarray | None = None
    inlier: np.ndarray | None = None
    pixels: np.ndarray | None = None
    fruit: str | None = None
    object_id: str | None = None
    frame_id: str | None = None
    path: str | None = None
    reference_diameter: float | None = None
    sensor: str | None = None
    extra: dict = field(default_factory=dict)

    @property
    def has_ellipsoid(self) -> bool:
        return self.center is not None and self.semiaxes is not None and self.rotation is not None


def save_crop(path: str | Path, crop: Crop) -> Path:
    """Write ``crop`` as ``.npz`` (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"points": np.asarray(crop.points, dtype=np.float32)}
    if crop.colors is not None:
        arrays["colors"] = np.asarray(crop.colors, dtype=np.uint8)
    if crop.volume is not None:
        arrays["volume"] = np.asarray(crop.volume, dtype=np.float64)
    for key in ("center", "semiaxes", "rotation"):
        if getattr(crop, key) is not None:
            arrays[key] = np.asarray(getattr(crop, key), dtype=np.float64)
    if crop.inlier is not None:
        arrays["inlier"] = np.asarray(crop.inlier, dtype=bool)
    if crop.reference_diameter is not None:
        arrays["reference_diameter"] = np.asarray(crop.reference_diameter, dtype=np.float64)
    if crop.pixels is not None:
        arrays["pixels"] = np.asarray(crop.pixels, dtype=np.int32)
    for key in _STRING_KEYS:
        if getattr(crop, key) is not None:
            arrays[key] = np.asarray(str(getattr(crop, key)))
    for key, value in crop.extra.items():
        arrays[key] = np.asarray(value)
    np.savez_compressed(path, **arrays)
    return path


def load_crop(path: str | Path, labels: dict[str, float] | None = None) -> Crop:
    """Read one crop file; raises `CropError` naming the file when it is unreadable or malformed.

    Args:
        path: ``.npz``, ``.ply`` or ``.pcd``.
        labels: ``{file name: volume_cm3}`` for point-cloud files (see `find_crops`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CROP_SUFFIXES:
        raise CropError(f"{path}: unsupported crop format {suffix!r}; valid formats: {list(CROP_SUFFIXES)}")
    try:
        crop = _load_npz(path) if suffix == ".npz" else _load_point_cloud(path, labels or {})
    except CropError:
        raise
    except Exception as error:  # noqa: BLE001 - any reader failure becomes one clear error naming the file
        raise CropError(f"{path}: cannot read crop ({type(error).__name__}: {error})") from error
    points = crop.points
    if points.ndim != 2 or points.shape[1] != 3:
        raise CropError(f"{path}: 'points' must have shape (N, 3), got {points.shape}")
    for key, row in (("pixels", (2,)), ("inlier", ()), ("colors", (3,))):
        value = getattr(crop, key)
        if value is not None and value.shape != (len(points), *row):
            expected = (len(points), *row)
            raise CropError(f"{path}: {key!r} must have shape {expected} (one row per point), got {value.shape}")
    if crop.pixels is not None and not np.issubdtype(crop.pixels.dtype, np.integer):
        raise CropError(f"{path}: 'pixels' must be integers (u, v), got {crop.pixels.dtype}")
    if crop.volume is not None and not math.isnan(crop.volume) and not (math.isfinite(crop.volume) and crop.volume > 0):
        raise CropError(f"{path}: 'volume' must be a positive volume in m³, got {crop.volume!r}")
    if crop.sensor is not None and crop.sensor not in SENSORS:
        raise CropError(f"{path}: 'sensor' must be one of {list(SENSORS)}, got {crop.sensor!r}")
    diameter = crop.reference_diameter
    if diameter is not None and not (math.isfinite(diameter) and 0 < diameter < 1):
        raise CropError(f"{path}: 'reference_diameter' is a ball's diameter in metres (0 < d < 1), got {diameter!r}")
    crop.path = str(path)
    return crop


def _load_npz(path: Path) -> Crop:
    with np.load(path, allow_pickle=False) as data:
        if "points" not in data:
            raise CropError(f"{path}: missing required key 'points' (keys: {sorted(data.files)})")
        crop = Crop(points=np.asarray(data["points"], dtype=np.float64))
        if "volume" in data:
            crop.volume = float(data["volume"])
        if "reference_diameter" in data:
            crop.reference_diameter = float(data["reference_diameter"])
        for key in _ARRAY_KEYS:
            if key in data:
                setattr(crop, key, np.asarray(data[key]))
        for key in _STRING_KEYS:
            if key in data:
                setattr(crop, key, str(data[key]))
        known = {"points", "volume", "reference_diameter", *_ARRAY_KEYS, *_STRING_KEYS}
        crop.extra = {key: np.asarray(data[key]) for key in data.files if key not in known}
    return crop


def _load_point_cloud(path: Path, labels: dict[str, float]) -> Crop:
    import open3d as o3d  # lazy: only point-cloud crops need it

    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise CropError(f"{path}: Open3D read no points (missing, empty or corrupt file)")
    colors = (np.asarray(cloud.colors) * 255).round().astype(np.uint8) if cloud.has_colors() else None
    volume_cm3 = labels.get(path.name)
    return Crop(points=points, colors=colors, volume=None if volume_cm3 is None else volume_cm3 * 1e-6)


def _read_labels(directory: Path) -> dict[str, float]:
    labels_path = directory / "labels.csv"
    if not labels_path.exists():
        return {}
    with labels_path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = {"file", "volume_cm3"} - set(reader.fieldnames or [])
        if missing:
            raise CropError(f"{labels_path}: missing columns {sorted(missing)}; expected 'file,volume_cm3'")
        labels = {}
        for line, row in enumerate(reader, start=2):
            volume = float(row["volume_cm3"])
            if not (math.isfinite(volume) and volume > 0):
                raise CropError(f"{labels_path} row {line} ({row['file']}): volume_cm3 must be positive, got {volume}")
            labels[row["file"]] = volume
        return labels


def find_crops(root: str | Path) -> list[Path]:
    """All crop files under ``root`` (recursive, sorted)."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"crop directory {root} does not exist")
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in CROP_SUFFIXES and p.is_file())


class CropDataset(torch.utils.data.Dataset):
    """Crops of a directory, read lazily; ``labels.csv`` files are picked up per folder."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.files = find_crops(root)
        self._labels: dict[Path, dict[str, float]] = {}

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> Crop:
        path = self.files[index]
        if path.suffix.lower() != ".npz" and path.parent not in self._labels:
            self._labels[path.parent] = _read_labels(path.parent)
        return load_crop(path, self._labels.get(path.parent))


def collate_crops(crops: list[Crop], dtype: torch.dtype = torch.float32) -> dict[str, Tensor | list]:
    """Pad ragged crops to ``points (B, N, 3)`` with ``mask (B, N)``.

    Ground truth missing from a crop is NaN in ``volume (B,)``, ``center``, ``semiaxes`` and ``rotation``.
    """
    batch = len(crops)
    longest = max((len(c.points) for c in crops), default=0)
    points = torch.zeros(batch, longest, 3, dtype=dtype)
    mask = torch.zeros(batch, longest, dtype=torch.bool)
    inlier = torch.zeros(batch, longest, dtype=torch.bool)
    volume = torch.full((batch,), float("nan"), dtype=torch.float64)
    center = torch.full((batch, 3), float("nan"), dtype=torch.float64)
    semiaxes = torch.full((batch, 3), float("nan"), dtype=torch.float64)
    rotation = torch.full((batch, 3, 3), float("nan"), dtype=torch.float64)
    for i, crop in enumerate(crops):
        n = len(crop.points)
        points[i, :n] = torch.as_tensor(crop.points, dtype=dtype)
        mask[i, :n] = True
        if crop.inlier is not None:
            inlier[i, :n] = torch.as_tensor(crop.inlier)
        if crop.volume is not None:
            volume[i] = crop.volume
        if crop.has_ellipsoid:
            center[i] = torch.as_tensor(crop.center, dtype=torch.float64)
            semiaxes[i] = torch.as_tensor(crop.semiaxes, dtype=torch.float64)
            rotation[i] = torch.as_tensor(crop.rotation, dtype=torch.float64)
    return {
        "points": points,
        "mask": mask,
        "inlier": inlier,
        "volume": volume,
        "center": center,
        "semiaxes": semiaxes,
        "rotation": rotation,
        "paths": [c.path for c in crops],
    }


def load_crops(root: str | Path) -> tuple[list[Crop], list[str]]:
    """Read every crop under ``root``; unreadable files are named in a warning, counted and skipped."""
    dataset = CropDataset(root)
    crops, skipped = [], []
    for index in range(len(dataset)):
        try:
            crops.append(dataset[index])
        except CropError as error:
            log.warning("skipping unreadable crop: %s", error)
            skipped.append(str(error))
    if skipped:
        log.warning("%d of %d crop files could not be read and were skipped", len(skipped), len(dataset))
    return crops, skipped

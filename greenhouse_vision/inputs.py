"""What `greenhouse_vision.api`'s ``predict`` takes, turned into items (numpy, OpenCV for images; no torch).

A path (a file or a folder, searched recursively), a list of paths, an array (a crop ``(N, 3)`` in metres, a padded
batch ``(B, N, 3)``, an RGB image ``(H, W, 3)``) or a list of arrays becomes one `_Item` per crop or image, with a
``reason`` instead of a value where it cannot be used (unreadable, wrong shape, empty), so that one bad item never
loses the others. `tile_items` cuts images into a classifier's square tiles.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CROP_SUFFIXES", "IMAGE_SUFFIXES", "tile_items"]

CROP_SUFFIXES = (".npz", ".ply", ".pcd")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


@dataclass
class _Item:
    source: str
    value: np.ndarray | None
    reason: str | None = None
    frame: str | None = None  # a tile's whole image
    box: list[int] | None = None  # a tile's x0, y0, x1, y1 in its frame
    reference_diameter: float | None = None  # metres: a reference ball, not a fruit


def tile_items(items: list[_Item], tiles: int, task: str = "mildew") -> list[_Item]:
    """Each usable image → its tiles (`tile_boxes`), named ``source#tileK``; unusable ones stay as they are.
    Only a classifier (``task``) tiles its input."""
    from greenhouse_vision.preprocess import tile_boxes

    if task != "mildew":
        raise ValueError(f"tiles: only an image classifier tiles its input, not a {task} model")
    out = []
    for item in items:
        if item.reason is not None:
            out.append(item)
            continue
        height, width = item.value.shape[:2]
        for k, (x0, y0, x1, y1) in enumerate(tile_boxes(height, width, tiles)):
            tile = np.ascontiguousarray(item.value[y0:y1, x0:x1])
            out.append(_Item(f"{item.source}#tile{k}", tile, frame=item.source, box=[x0, y0, x1, y1]))
    return out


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
            if not str(item).strip():  # Path("") is the current folder: a blank name must not scan it all
                raise ValueError("an empty path: give a crop or image file, or a folder of them")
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
        from greenhouse_vision.preprocess import padding_problem

        problem = padding_problem(inputs, "pass a list of the crops' own (N_i, 3) points instead")
        if problem:
            raise ValueError(problem)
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
        diameter = None
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                points = np.asarray(data["points"], dtype=np.float64)
                if "reference_diameter" in data:
                    diameter = float(data["reference_diameter"])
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
    if diameter is not None and not (np.isfinite(diameter) and 0 < diameter < 1):
        return _Item(str(path), None, f"'reference_diameter' is a ball's diameter in metres, got {diameter!r}")
    return _Item(str(path), points, reference_diameter=diameter)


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
        elif array.shape[0] == 0 or array.shape[1] == 0:
            items.append(
                _Item(f"image {index}", None, f"the image is empty ({array.shape[0]}×{array.shape[1]} pixels)")
            )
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

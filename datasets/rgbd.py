"""From RealSense captures to per-fruit crops: RGB-D frames, back-projection, box and colour cropping.

Frames come from a RealSense ``.bag`` (Open3D's ``RSBagReader``, depth aligned to colour) or from a folder of
aligned colour and 16-bit depth PNGs::

    frames/color/000123.png   frames/depth/000123.png   frames/intrinsic.json

``intrinsic.json`` is Open3D's ``PinholeCameraIntrinsic`` format (``width``, ``height``, ``intrinsic_matrix``
column-major) and may carry ``depth_scale`` (depth units per metre; RealSense: 1000), as the file that
``RSBagReader.save_frames`` writes does. Points are metres in the camera frame (x right, y down, z forward);
depth beyond ``truncation`` (default 1.5 m, where the D435's error grows fast) is dropped.

Each fruit is cut out either by a detector's 2D box (pixels in the box, then the fruit's own depth cluster, so
the board behind and leaves in front are dropped) or by an HSV colour mask whose connected components are the
objects. ``python -m greenhouse_vision.datasets.rgbd --help`` writes crop ``.npz`` files (DESIGN format) with
frame and object ids.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from greenhouse_vision.datasets.boxes import Box, read_boxes, read_truth
from greenhouse_vision.datasets.crops import SENSORS, Crop, save_crop
from greenhouse_vision.datasets.leaves import IMAGE_SUFFIXES
from greenhouse_vision.preprocess import MIN_POINTS

__all__ = [
    "Intrinsics",
    "RGBDFrame",
    "Box",
    "CropSettings",
    "read_intrinsics",
    "read_frame_folder",
    "read_bag",
    "read_boxes",
    "read_truth",
    "crop_boxes",
    "crop_colour",
    "write_crops",
    "ColourMask",
    "IngestReport",
    "ingest",
]

log = logging.getLogger(__name__)

SEPARATIONS = ("largest", "median", "none")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for a ``width × height`` image."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def to_json(self, path: str | Path, depth_scale: float | None = None) -> Path:
        """Write Open3D's ``PinholeCameraIntrinsic`` JSON (column-major matrix), plus ``depth_scale``."""
        matrix = [self.fx, 0.0, 0.0, 0.0, self.fy, 0.0, self.cx, self.cy, 1.0]
        data = {"width": self.width, "height": self.height, "intrinsic_matrix": matrix}
        if depth_scale is not None:
            data["depth_scale"] = depth_scale
        path = Path(path)
        path.write_text(json.dumps(data, indent=2))
        return path

    def to_open3d(self):
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy, self.cx, self.cy)


def read_intrinsics(path: str | Path) -> tuple[Intrinsics, float | None]:
    """Intrinsics (and ``depth_scale`` when the file has one) from Open3D's JSON; clear errors otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file {path} does not exist (Open3D PinholeCameraIntrinsic JSON)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON: {error}") from error
    if "intrinsic_matrix" not in data and isinstance(data.get("intrinsic"), dict):
        data = {**data["intrinsic"], **{k: v for k, v in data.items() if k == "depth_scale"}}  # bag metadata
    missing = [key for key in ("width", "height", "intrinsic_matrix") if key not in data]
    if missing:
        raise ValueError(f"{path}: missing {missing}; expected Open3D's {{width, height, intrinsic_matrix}}")
    matrix = np.asarray(data["intrinsic_matrix"], dtype=float)
    if matrix.size != 9:
        raise ValueError(f"{path}: intrinsic_matrix must have 9 values (column-major 3×3), got {matrix.size}")
    k = matrix.reshape(3, 3).T  # column-major
    intrinsics = Intrinsics(int(data["width"]), int(data["height"]), k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    if intrinsics.fx <= 0 or intrinsics.fy <= 0:
        raise ValueError(f"{path}: focal lengths must be positive, got fx={intrinsics.fx}, fy={intrinsics.fy}")
    scale = data.get("depth_scale")
    return intrinsics, (float(scale) if scale is not None else None)


@dataclass
class RGBDFrame:
    """One aligned colour + depth frame.

    Attributes:
        color: ``(H, W, 3)`` uint8 RGB.
        depth: ``(H, W)`` uint16 depth units (0 = no reading).
        intrinsics: of the (aligned) depth image.
        depth_scale: depth units per metre (RealSense: 1000).
        frame_id: e.g. the file stem.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    depth_scale: float
    frame_id: str = "0"

    def __post_init__(self):
        if self.color.ndim != 3 or self.color.shape[2] != 3:
            raise ValueError(f"frame {self.frame_id}: colour must be (H, W, 3) RGB, got {self.color.shape}")
        if self.depth.ndim != 2:
            raise ValueError(f"frame {self.frame_id}: depth must be (H, W), got {self.depth.shape}")
        if self.color.shape[:2] != self.depth.shape:
            raise ValueError(
                f"frame {self.frame_id}: colour {self.color.shape[1]}×{self.color.shape[0]} and depth "
                f"{self.depth.shape[1]}×{self.depth.shape[0]} differ; align depth to colour first"
            )
        size = (self.intrinsics.width, self.intrinsics.height)
        if size != (self.depth.shape[1], self.depth.shape[0]):
            raise ValueError(
                f"frame {self.frame_id}: intrinsics are for {size[0]}×{size[1]}, images are "
                f"{self.depth.shape[1]}×{self.depth.shape[0]}"
            )
        if not self.depth_scale or self.depth_scale <= 0:
            raise ValueError(
                f"frame {self.frame_id}: depth_scale must be positive (units per metre), got {self.depth_scale}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape

    def point_map(self, truncation: float = 1.5) -> np.ndarray:
        """``(H, W, 3)`` float32 camera-frame points; NaN where depth is missing or beyond ``truncation`` m."""
        z = self.depth.astype(np.float32) / np.float32(self.depth_scale)
        z[(z <= 0) | (z > truncation)] = np.nan
        k = self.intrinsics
        u = (np.arange(z.shape[1], dtype=np.float32) - np.float32(k.cx)) / np.float32(k.fx)
        v = (np.arange(z.shape[0], dtype=np.float32) - np.float32(k.cy)) / np.float32(k.fy)
        out = np.empty((*z.shape, 3), np.float32)
        np.multiply(z, u[None, :], out=out[..., 0])
        np.multiply(z, v[:, None], out=out[..., 1])
        out[..., 2] = z
        return out

    def point_cloud(self, truncation: float = 1.5):
        """The whole frame as an Open3D ``PointCloud`` (RGBDImage → PointCloud), coloured, truncated."""
        import open3d as o3d

        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(self.color)),
            o3d.geometry.Image(np.ascontiguousarray(self.depth)),
            depth_scale=self.depth_scale,
            depth_trunc=truncation,
            convert_rgb_to_intensity=False,
        )
        return o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, self.intrinsics.to_open3d())


def _read_png(path: Path, depth: bool) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if depth else cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    if depth:
        if image.ndim != 2 or image.dtype != np.uint16:
            raise ValueError(f"{path}: depth must be a single-channel 16-bit PNG, got {image.dtype} {image.shape}")
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_frame_folder(
    root: str | Path, intrinsics: str | Path | None = None, depth_scale: float | None = None
) -> Iterator[RGBDFrame]:
    """Frames of ``root/color`` + ``root/depth`` matched by file stem, in name order.

    Args:
        root: the folder.
        intrinsics: the JSON (default ``root/intrinsic.json``).
        depth_scale: depth units per metre; needed when the JSON has none.

    Raises:
        FileNotFoundError / ValueError: missing folders, intrinsics or depth scale, colour frames without a
            depth frame (all listed), unreadable or mis-sized images.
    """
    root = Path(root)
    color_dir, depth_dir = root / "color", root / "depth"
    for folder in (color_dir, depth_dir):
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder} does not exist; expected {root}/color and {root}/depth")
    camera, file_scale = read_intrinsics(intrinsics or root / "intrinsic.json")
    scale = depth_scale or file_scale
    if scale is None:
        raise ValueError(
            "no depth scale: pass --depth-scale (depth units per metre, 1000 for RealSense) or add "
            "'depth_scale' to the intrinsics JSON"
        )
    colors = {p.stem: p for p in sorted(color_dir.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}
    depths = {p.stem: p for p in sorted(depth_dir.iterdir()) if p.suffix.lower() == ".png"}
    if not colors:
        raise ValueError(f"{color_dir} holds no images")
    missing = sorted(set(colors) - set(depths))
    if missing:
        raise ValueError(f"{len(missing)} colour frames have no depth frame in {depth_dir}: {missing[:10]}")
    for stem, path in colors.items():
        yield RGBDFrame(_read_png(path, False), _read_png(depths[stem], True), camera, scale, stem)


# Open3D plays a bag back on a thread of its own: on a loaded machine it can report the end of the file before it
# has handed out a single frame. An open that gives none is retried this many times in all.
BAG_OPEN_ATTEMPTS = 3


def read_bag(path: str | Path, depth_scale: float | None = None) -> Iterator[RGBDFrame]:
    """Frames of a RealSense ``.bag`` through Open3D (depth aligned to colour); needs libusb-1.0-0. An open that
    yields no frame is retried (`BAG_OPEN_ATTEMPTS` in all) before the bag is called empty."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"bag file {path} does not exist")
    for _ in range(BAG_OPEN_ATTEMPTS):
        frames = _bag_frames(o3d, path, depth_scale)
        first = next(frames, None)  # a bag Open3D cannot read, or without depth, raises here at once
        if first is not None:
            yield first
            yield from frames
            return
    raise ValueError(f"{path}: no frame with depth could be read (opened {BAG_OPEN_ATTEMPTS} times)")


def _bag_frames(o3d, path: Path, depth_scale: float | None) -> Iterator[RGBDFrame]:
    """One pass of Open3D's reader over the bag (none where it reaches the end before a frame)."""
    reader = o3d.t.io.RSBagReader()
    if not reader.open(str(path)):
        raise ValueError(f"{path}: Open3D cannot open it as a RealSense bag")
    try:
        metadata = reader.metadata
        if str(metadata.depth_format) != "Z16":
            raise ValueError(
                f"{path} has no Z16 depth stream (depth format {str(metadata.depth_format) or 'none'}); record "
                "the depth stream with the colour"
            )
        intrinsic = metadata.intrinsics
        camera = Intrinsics(
            metadata.width, metadata.height, *intrinsic.get_focal_length(), *intrinsic.get_principal_point()
        )
        scale = depth_scale or metadata.depth_scale
        index = 0
        while not reader.is_eof():
            rgbd = reader.next_frame()
            depth = np.asarray(rgbd.depth.to_legacy()).squeeze()
            if depth.size == 0:  # the reader hands out an empty frame when it reaches the end
                break
            color = np.asarray(rgbd.color.to_legacy())
            yield RGBDFrame(color, depth.astype(np.uint16), camera, scale, f"{index:06d}")
            index += 1
    finally:
        reader.close()


@dataclass(frozen=True)
class CropSettings:
    """How the fruit's own points are kept inside a box or colour region.

    Attributes:
        separation: ``largest`` — the largest depth-continuous region (neighbouring pixels whose depths differ
            by less than ``edge_m`` + ``edge_relative``·z² are connected), its pixels weighted towards the
            box centre; ``median`` — points within
            ``gate_m`` of the median depth; ``none`` — every valid pixel.
        edge_m, edge_relative: the depth step that separates regions (metres, and a z²-growing part for the
            sensor's noise).
        gate_m: the median gate's half-width (a fruit's visible depth extent is about its radius).
        truncation: drop depth beyond this (metres).
        min_points: smaller crops are dropped (counted, with a warning).
    """

    separation: str = "largest"
    edge_m: float = 0.01
    edge_relative: float = 0.01
    gate_m: float = 0.04
    truncation: float = 1.5
    min_points: int = 50

    def __post_init__(self):
        if self.separation not in SEPARATIONS:
            raise ValueError(f"unknown separation {self.separation!r}; valid separations: {list(SEPARATIONS)}")
        if self.min_points < MIN_POINTS:
            raise ValueError(f"min_points must be ≥ {MIN_POINTS}, got {self.min_points}")


def _largest_region(z: np.ndarray, valid: np.ndarray, settings: CropSettings) -> np.ndarray:
    """The largest 4-connected region of ``valid`` pixels without a depth step (``(h, w)`` bool).

    Across every step between two valid neighbours (depths differ by more than ``edge_m`` +
    ``edge_relative``·z²) the farther pixel is removed, so an object and what lies behind it are never
    4-adjacent; removed pixels next to the chosen region that lie within ``gate_m`` of its median depth (the
    fruit's own steep rim) are put back.
    """
    import cv2

    limit = settings.edge_m + settings.edge_relative * np.where(valid, z, 0.0) ** 2
    filled = np.where(valid, z, 0.0)
    far = np.zeros_like(valid)
    for axis in (0, 1):
        first = [slice(None), slice(None)]
        second = [slice(None), slice(None)]
        first[axis], second[axis] = slice(None, -1), slice(1, None)
        first, second = tuple(first), tuple(second)
        step = valid[first] & valid[second] & (np.abs(filled[second] - filled[first]) > limit[first])
        far[first] |= step & (filled[first] > filled[second])
        far[second] |= step & (filled[second] > filled[first])
    connected = valid & ~far
    count, labels = cv2.connectedComponents(connected.astype(np.uint8), connectivity=4)
    if count <= 1:
        return np.zeros_like(valid)
    # region size counted with a Gaussian weight around the window's centre (σ = a quarter of its size): a
    # detector centres its box on the fruit, while the board and leaves crowd its edges, so a loose box still
    # picks the fruit
    height, width = valid.shape
    rows = np.exp(-0.5 * ((np.arange(height) - (height - 1) / 2) / max(height / 4, 1)) ** 2)
    cols = np.exp(-0.5 * ((np.arange(width) - (width - 1) / 2) / max(width / 4, 1)) ** 2)
    sizes = np.bincount(labels.ravel(), weights=np.outer(rows, cols).ravel(), minlength=count)
    sizes[0] = 0
    region = labels == int(sizes.argmax())
    rim = _dilate(region) & far & (np.abs(filled - np.median(z[region])) < settings.gate_m)
    return region | rim


def _dilate(mask: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _separate(points: np.ndarray, valid: np.ndarray, settings: CropSettings) -> np.ndarray:
    z = points[..., 2]
    if settings.separation == "none" or not valid.any():
        return valid
    if settings.separation == "median":
        return valid & (np.abs(z - np.nanmedian(z[valid])) <= settings.gate_m)
    return _largest_region(z, valid, settings)


def _make_crop(frame, points, rows, cols, keep, object_id, fruit, extra=None) -> Crop:
    ys, xs = np.nonzero(keep)
    ys, xs = ys + rows.start, xs + cols.start
    return Crop(
        points=points[ys, xs].astype(np.float64),
        colors=frame.color[ys, xs],
        fruit=fruit,
        object_id=object_id,
        frame_id=frame.frame_id,
        pixels=np.stack([xs, ys], axis=1).astype(np.int32),  # (u, v)
        extra=dict(extra or {}),
    )


def crop_boxes(
    frame: RGBDFrame, boxes: Sequence[Box], settings: CropSettings = CropSettings(), points: np.ndarray | None = None
) -> tuple[list[Crop], list[str]]:
    """One crop per box: the valid pixels inside it (clipped to the image), then the fruit's depth region.

    Returns:
        the crops, and a message per box that gave none (outside the image, too few points).
    """
    points = frame.point_map(settings.truncation) if points is None else points
    height, width = frame.shape
    crops, skipped = [], []
    for box in boxes:
        x1, y1 = max(0, int(np.floor(box.x1))), max(0, int(np.floor(box.y1)))
        x2, y2 = min(width, int(np.ceil(box.x2))), min(height, int(np.ceil(box.y2)))
        if x2 <= x1 or y2 <= y1:
            skipped.append(f"frame {frame.frame_id} object {box.object_id}: box outside the {width}×{height} image")
            continue
        rows, cols = slice(y1, y2), slice(x1, x2)
        window = points[rows, cols]
        keep = _separate(window, np.isfinite(window[..., 2]), settings)
        if keep.sum() < settings.min_points:
            skipped.append(
                f"frame {frame.frame_id} object {box.object_id}: {int(keep.sum())} points, fewer "
                f"than {settings.min_points}"
            )
            continue
        extra = {"box": np.asarray([box.x1, box.y1, box.x2, box.y2], np.float32)}
        crop = _make_crop(frame, points, rows, cols, keep, box.object_id, box.fruit, extra)
        if box.diameter_mm is not None:
            crop.reference_diameter = box.diameter_mm / 1000.0
        crops.append(crop)
    return crops, skipped


@dataclass(frozen=True)
class ColourMask:
    """HSV ranges (OpenCV scale: H 0–179, S and V 0–255); several ranges are OR-ed (red wraps around 0)."""

    ranges: tuple[tuple[tuple[int, int, int], tuple[int, int, int]], ...] = (((5, 120, 80), (25, 255, 255)),)
    min_area: int = 200
    open_px: int = 3
    fruit: str | None = "tangerine"


def crop_colour(
    frame: RGBDFrame, mask: ColourMask = ColourMask(), settings: CropSettings = CropSettings()
) -> tuple[list[Crop], list[str]]:
    """One crop per connected component of the colour mask (objects ``c0``, ``c1``, ... per frame)."""
    import cv2

    hsv = cv2.cvtColor(frame.color, cv2.COLOR_RGB2HSV)
    selected = np.zeros(frame.shape, np.uint8)
    for low, high in mask.ranges:
        selected |= cv2.inRange(hsv, np.asarray(low, np.uint8), np.asarray(high, np.uint8))
    if mask.open_px > 1:
        selected = cv2.morphologyEx(selected, cv2.MORPH_OPEN, np.ones((mask.open_px, mask.open_px), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(selected, connectivity=8)
    points = frame.point_map(settings.truncation)
    crops, skipped = [], []
    order = sorted(range(1, count), key=lambda i: (stats[i, cv2.CC_STAT_TOP], stats[i, cv2.CC_STAT_LEFT]))
    for number, label in enumerate(order):
        if stats[label, cv2.CC_STAT_AREA] < mask.min_area:
            continue
        x, y, w, h = (
            stats[label, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
        )
        rows, cols = slice(y, y + h), slice(x, x + w)
        window = points[rows, cols]
        inside = (labels[rows, cols] == label) & np.isfinite(window[..., 2])
        keep = _separate(window, inside, settings) & inside
        object_id = f"c{number}"
        if keep.sum() < settings.min_points:
            skipped.append(f"frame {frame.frame_id} object {object_id}: {int(keep.sum())} points")
            continue
        crops.append(_make_crop(frame, points, rows, cols, keep, object_id, mask.fruit))
    return crops, skipped


def write_crops(crops: Sequence[Crop], out: str | Path, truth: dict[str, dict] | None = None) -> list[Path]:
    """Save crops as ``out/<frame>_<object>.npz``, with ground truth merged by ``object_id``."""
    out = Path(out)
    paths = []
    for crop in crops:
        entry = (truth or {}).get(str(crop.object_id))
        if entry is not None:
            crop.volume = entry["volume"]
            if "semiaxes" in entry:
                crop.semiaxes = entry["semiaxes"]
        paths.append(save_crop(out / f"{crop.frame_id}_{crop.object_id}.npz", crop))
    return paths


@dataclass
class IngestReport:
    """What `ingest` did: frames read, crops written, boxes/components that gave no crop, objects without truth."""

    frames: int = 0
    crops: int = 0
    skipped: list[str] = field(default_factory=list)
    without_truth: set[str] = field(default_factory=set)
    paths: list[Path] = field(default_factory=list)


def ingest(
    frames: Iterator[RGBDFrame],
    out: str | Path,
    boxes: dict[str, list[Box]] | None = None,
    colour: ColourMask | None = None,
    truth: dict[str, dict] | None = None,
    settings: CropSettings = CropSettings(),
    progress: bool = True,
    sensor: str | None = None,
) -> IngestReport:
    """Crop every frame by its boxes (or by colour) and write the crops; see the module docstring. ``sensor``
    (`datasets.crops.SENSORS`: ``"stereo"``, ``"tof"``) records which kind of depth camera took the capture."""
    from tqdm import tqdm

    if (boxes is None) == (colour is None):
        raise ValueError("give either boxes (a detector's output) or a colour mask, not both or neither")
    if sensor is not None and sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {list(SENSORS)}, got {sensor!r}")
    report = IngestReport()
    for frame in tqdm(frames, desc="frames", unit="frame", disable=not progress):
        report.frames += 1
        if boxes is not None:
            crops, skipped = crop_boxes(frame, boxes.get(frame.frame_id, []), settings)
        else:
            crops, skipped = crop_colour(frame, colour, settings)
        report.skipped += skipped
        for crop in crops:
            crop.sensor = sensor
        if truth is not None:
            report.without_truth |= {str(c.object_id) for c in crops if str(c.object_id) not in truth}
        report.paths += write_crops(crops, out, truth)
        report.crops += len(crops)
    if boxes is not None and report.frames and not report.crops and boxes:
        log.warning("no crop written: do the boxes' frame names (%s, ...) match the frame files?", next(iter(boxes)))
    return report


def main(argv: list[str] | None = None) -> int:
    import argparse

    import yaml

    parser = argparse.ArgumentParser(
        prog="python -m greenhouse_vision.datasets.rgbd", description="RealSense captures → per-fruit crop .npz files"
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--frames", help="folder with color/, depth/ (16-bit PNG) and intrinsic.json")
    source.add_argument("--bag", help="a RealSense .bag recording")
    parser.add_argument("--intrinsics", help="Open3D PinholeCameraIntrinsic JSON (default FRAMES/intrinsic.json)")
    parser.add_argument("--depth-scale", type=float, help="depth units per metre (RealSense: 1000)")
    crop = parser.add_mutually_exclusive_group(required=True)
    crop.add_argument("--boxes", help="CSV/JSON of boxes: frame,x1,y1,x2,y2,object_id[,class]")
    crop.add_argument("--colour", nargs="?", const="default", help="HSV mask: a YAML with ranges/min_area/fruit")
    parser.add_argument("--truth", help="CSV object_id,volume_cm3[,axes_mm] merged into the crops")
    parser.add_argument("--out", required=True, help="folder for the crop .npz files")
    parser.add_argument("--truncation", type=float, default=1.5, help="drop depth beyond this many metres")
    parser.add_argument("--separation", default="largest", choices=SEPARATIONS)
    parser.add_argument("--min-points", type=int, default=50)
    parser.add_argument(
        "--sensor",
        choices=SENSORS,
        help="the kind of depth camera (stereo: RealSense D4xx, ZED; tof: Azure Kinect, Orbbec Femto), kept in "
        "each crop",
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        settings = CropSettings(args.separation, truncation=args.truncation, min_points=args.min_points)
        if args.frames:
            frames = read_frame_folder(args.frames, args.intrinsics, args.depth_scale)
        else:
            frames = read_bag(args.bag, args.depth_scale)
        boxes = read_boxes(args.boxes) if args.boxes else None
        colour = None
        if args.colour:
            colour = ColourMask()
            if args.colour != "default":
                data = yaml.safe_load(Path(args.colour).read_text()) or {}
                ranges = tuple(tuple(tuple(bound) for bound in pair) for pair in data.pop("ranges", colour.ranges))
                colour = ColourMask(ranges=ranges, **data)
        truth = read_truth(args.truth) if args.truth else None
        report = ingest(
            frames, args.out, boxes, colour, truth, settings, progress=not args.no_progress, sensor=args.sensor
        )
    except (FileNotFoundError, ValueError, TypeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{report.frames} frames → {report.crops} crops in {args.out}")
    for message in report.skipped[:20]:
        print(f"  skipped: {message}")
    if len(report.skipped) > 20:
        print(f"  ... and {len(report.skipped) - 20} more skipped")
    if report.without_truth:
        print(f"  no ground truth for {sorted(report.without_truth)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

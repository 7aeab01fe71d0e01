"""A capture's annotations: detector boxes per frame (reference balls among them) and measured volumes per object.

`read_boxes` reads ``frame,x1,y1,x2,y2,object_id[,class][,diameter_mm]`` (CSV or JSON), `read_truth`
``object_id,volume_cm3[,axes_mm]``; both name the file and row of what they refuse. `datasets.rgbd` cuts crops
with them.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Box", "frame_key", "read_boxes", "read_truth"]


@dataclass(frozen=True)
class Box:
    """A detector's box in pixels (x to the right, y down; x2/y2 exclusive) on one frame."""

    frame_id: str
    x1: float
    y1: float
    x2: float
    y2: float
    object_id: str
    fruit: str | None = None
    diameter_mm: float | None = None  # a reference ball of this diameter, not a fruit


def read_boxes(path: str | Path) -> dict[str, list[Box]]:
    """Boxes per frame from CSV (``frame,x1,y1,x2,y2,object_id[,class][,diameter_mm]``) or JSON (a list of such
    records). A box with a ``diameter_mm`` is a reference ball of that diameter (its crop gives the capture's depth
    scale), not a fruit."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"boxes file {path} does not exist")
    if path.suffix.lower() == ".json":
        rows = json.loads(path.read_text())
        if not isinstance(rows, list):
            raise ValueError(f"{path}: expected a JSON list of boxes")
    else:
        with path.open(newline="") as handle:
            rows = list(csv.DictReader(handle))
    boxes: dict[str, list[Box]] = {}
    for line, row in enumerate(rows, start=2):
        missing = [key for key in ("frame", "x1", "y1", "x2", "y2", "object_id") if key not in row]
        if missing:
            raise ValueError(f"{path} row {line}: missing {missing}; columns are frame,x1,y1,x2,y2,object_id[,class]")
        x1, y1, x2, y2 = (float(row[key]) for key in ("x1", "y1", "x2", "y2"))
        if x2 <= x1 or y2 <= y1:
            raise ValueError(f"{path} row {line}: empty box ({x1}, {y1}, {x2}, {y2})")
        frame = frame_key(row["frame"])
        diameter = row.get("diameter_mm")
        if diameter not in (None, ""):
            diameter = float(diameter)
            if not (np.isfinite(diameter) and 5 <= diameter <= 500):
                raise ValueError(f"{path} row {line}: diameter_mm is a ball's diameter in mm (5–500), got {diameter}")
        else:
            diameter = None
        box = Box(frame, x1, y1, x2, y2, str(row["object_id"]), row.get("class") or None, diameter)
        boxes.setdefault(frame, []).append(box)
    return boxes


def frame_key(frame) -> str:
    """A frame's key: its file stem (``frames/0001.png`` → ``0001``)."""
    return Path(str(frame)).stem


def read_truth(path: str | Path) -> dict[str, dict]:
    """Ground truth per object from CSV ``object_id,volume_cm3[,axes_mm]`` (axes: three full axis lengths in
    mm, e.g. caliper diameters, separated by spaces or ``;``) → ``{object_id: {volume (m³), semiaxes (m)}}``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ground-truth file {path} does not exist")
    truth = {}
    with path.open(newline="") as handle:
        for line, row in enumerate(csv.DictReader(handle), start=2):
            if "object_id" not in row or "volume_cm3" not in row:
                raise ValueError(f"{path} row {line}: columns must be object_id,volume_cm3[,axes_mm]")
            volume = float(row["volume_cm3"])
            if not (np.isfinite(volume) and volume > 0):
                raise ValueError(
                    f"{path} row {line} (object {row['object_id']}): volume_cm3 must be positive, got {volume}"
                )
            entry = {"volume": volume * 1e-6}
            if row.get("axes_mm"):
                axes = [float(a) for a in row["axes_mm"].replace(";", " ").split()]
                if len(axes) != 3:
                    raise ValueError(f"{path} row {line}: axes_mm needs three lengths, got {row['axes_mm']!r}")
                entry["semiaxes"] = np.sort(np.asarray(axes) / 2000.0)[::-1]
            truth[str(row["object_id"])] = entry
    return truth

"""RGB-D ingestion speed on a rendered 1280×720 scene with 14 fruit at about 1 m.

.venv/bin/python benchmarks/rgbd_speed.py [--repeats 20]

Times, per frame: reading the colour + 16-bit depth PNGs, back-projection to a point map, cropping the 14
boxes (depth-region separation), the whole ingestion (all three), and Open3D's RGBDImage → PointCloud.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from _timing import timings

from greenhouse_vision.datasets.rgbd import crop_boxes, read_boxes, read_frame_folder
from greenhouse_vision.datasets.synthetic.scene import SceneSpec, render_scene


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        scene = render_scene(Path(folder), SceneSpec())
        boxes = read_boxes(scene / "boxes.csv")
        frame = next(read_frame_folder(scene))
        points = frame.point_map()

        def ingest():
            current = next(read_frame_folder(scene))
            return crop_boxes(current, boxes[current.frame_id])

        cases = {
            "read colour + depth PNGs": lambda: next(read_frame_folder(scene)),
            "back-project (point map)": frame.point_map,
            "crop 14 boxes": lambda: crop_boxes(frame, boxes[frame.frame_id], points=points),
            "ingest a frame (all of the above)": ingest,
            "Open3D RGBDImage → PointCloud": frame.point_cloud,
        }
        print(f"1280×720 frame, {len(boxes[frame.frame_id])} fruit, median of {args.repeats} runs")
        for name, call in cases.items():
            print(f"  {name:<36} {statistics.median(timings(call, args.repeats, warmup=2)) * 1e3:7.1f} ms")


if __name__ == "__main__":
    main()

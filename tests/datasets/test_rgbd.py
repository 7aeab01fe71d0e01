import csv
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from greenhouse_vision import evaluate
from greenhouse_vision.datasets.crops import load_crop, load_crops
from greenhouse_vision.datasets.rgbd import (
    Box,
    ColourMask,
    CropSettings,
    Intrinsics,
    RGBDFrame,
    crop_boxes,
    crop_colour,
    main,
    read_bag,
    read_boxes,
    read_frame_folder,
    read_intrinsics,
    read_truth,
)
from greenhouse_vision.datasets.synthetic.scene import SceneSpec, render_scene
from greenhouse_vision.datasets.synthetic.sensor import D435
from greenhouse_vision.models import build_model

SMALL = Intrinsics(40, 30, 50.0, 50.0, 19.5, 14.5)
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def _frame(depth_m: np.ndarray, color=None, frame_id="f0") -> RGBDFrame:
    height, width = depth_m.shape
    color = np.zeros((height, width, 3), np.uint8) if color is None else color
    k = Intrinsics(width, height, 50.0, 50.0, (width - 1) / 2, (height - 1) / 2)
    return RGBDFrame(color, np.round(depth_m * 1000).astype(np.uint16), k, 1000.0, frame_id)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return render_scene(tmp_path_factory.mktemp("scene"), SceneSpec(frames=3, seed=1))


def test_intrinsics_round_trip_and_open3d_layout(tmp_path):
    path = SMALL.to_json(tmp_path / "intrinsic.json", depth_scale=1000.0)
    data = json.loads(path.read_text())
    assert data["intrinsic_matrix"][6:8] == [19.5, 14.5]  # column-major: cx, cy in the third column
    assert data["intrinsic_matrix"] == [50.0, 0.0, 0.0, 0.0, 50.0, 0.0, 19.5, 14.5, 1.0]  # no skew, as Open3D has it
    intrinsics, scale = read_intrinsics(path)
    assert intrinsics == SMALL and scale == 1000.0
    o3d_intrinsics = intrinsics.to_open3d()
    assert o3d_intrinsics.get_focal_length() == (50.0, 50.0) and o3d_intrinsics.width == 40


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ('{"width": 4, "height": 3}', "missing \\['intrinsic_matrix'\\]"),
        ('{"width": 4, "height": 3, "intrinsic_matrix": [1, 2, 3]}', "9 values"),
        ('{"width": 4, "height": 3, "intrinsic_matrix": [0, 0, 0, 0, 1, 0, 1, 1, 1]}', "focal lengths"),
    ],
)
def test_bad_intrinsics(tmp_path, content, message):
    path = tmp_path / "intrinsic.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        read_intrinsics(path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_intrinsics(tmp_path / "missing.json")


def test_point_map_matches_open3d_point_cloud(scene):
    frame = next(read_frame_folder(scene))
    points = frame.point_map(truncation=1.05)
    valid = np.isfinite(points[..., 2])
    cloud = np.asarray(frame.point_cloud(truncation=1.05).points)
    assert len(cloud) == valid.sum() > 0
    np.testing.assert_allclose(np.sort(cloud[:, 2]), np.sort(points[valid][:, 2]), atol=1e-6)
    np.testing.assert_allclose(cloud.mean(0), points[valid].astype(np.float64).mean(0), atol=1e-6)
    assert (points[valid][:, 2] <= 1.05).all()


def test_box_crop_keeps_the_fruit_and_drops_board_and_leaf():
    depth = np.full((30, 40), 1.20)  # the board
    depth[8:20, 10:22] = 0.80  # the fruit, 12 × 12 pixels
    depth[8:12, 10:14] = 0.70  # a leaf in front of one corner
    depth[15, 15] = 0.0  # a dropout inside the fruit
    frame = _frame(depth)
    (crop,), skipped = crop_boxes(frame, [Box("f0", 6, 5, 26, 24, "T1", "tomato")])
    assert skipped == []
    pixels = {(v, u) for u, v in crop.pixels}
    fruit = {(r, c) for r in range(8, 20) for c in range(10, 22)} - {
        (r, c) for r in range(8, 12) for c in range(10, 14)
    }
    assert pixels == fruit - {(15, 15)}
    np.testing.assert_allclose(crop.points[:, 2], 0.80, atol=1e-6)
    assert crop.object_id == "T1" and crop.fruit == "tomato" and crop.frame_id == "f0"
    # without separation the board and leaf come along
    (everything,), _ = crop_boxes(frame, [Box("f0", 6, 5, 26, 24, "T1")], CropSettings("none", min_points=9))
    assert len(everything.points) == 20 * 19 - 1


def test_boxes_outside_or_empty_are_reported():
    depth = np.full((30, 40), 0.9)
    depth[:, 30:] = 0.0  # no depth on the right
    frame = _frame(depth)
    boxes = [
        Box("f0", -10, -10, 8, 8, "clipped"),  # partly outside: clipped to the image
        Box("f0", 50, 0, 60, 10, "outside"),
        Box("f0", 31, 0, 39, 29, "empty"),
    ]
    crops, skipped = crop_boxes(frame, boxes, CropSettings(min_points=9))
    assert [c.object_id for c in crops] == ["clipped"] and len(crops[0].points) == 64
    assert "outside the 40×30 image" in skipped[0] and "0 points, fewer than 9" in skipped[1]


def test_colour_mask_components_are_objects():
    color = np.full((30, 40, 3), (40, 120, 40), np.uint8)  # green leaves
    color[2:10, 3:11] = (240, 140, 20)  # orange blob, top-left
    color[15:27, 20:34] = (235, 130, 30)  # orange blob, bottom-right
    depth = np.full((30, 40), 1.0)
    crops, skipped = crop_colour(_frame(depth, color), ColourMask(min_area=20), CropSettings(min_points=9))
    assert [c.object_id for c in crops] == ["c0", "c1"] and skipped == []
    assert [len(c.points) for c in crops] == [64, 168]
    assert crops[0].fruit == "tangerine" and (crops[0].colors == (240, 140, 20)).all()


def test_rendered_scene_round_trip(scene):
    """14 fruit at about 1 m: the crops hold their fruit's visible points only, RANSAC recovers the volumes."""
    boxes, truth = read_boxes(scene / "boxes.csv"), read_truth(scene / "truth.csv")
    assert len(truth) == 14
    crops = []
    for frame in read_frame_folder(scene):
        labels = cv2.imread(str(scene / "labels" / f"{frame.frame_id}.png"), cv2.IMREAD_UNCHANGED).astype(int) - 2
        frame_crops, skipped = crop_boxes(frame, boxes[frame.frame_id])
        assert skipped == [] and len(frame_crops) == 14
        for crop in frame_crops:
            index = int(crop.object_id[1:])
            cols, rows = crop.pixels.T
            visible = ((labels == index) & (frame.depth > 0)).sum()
            assert (labels[rows, cols] == index).sum() / visible >= 0.95
            assert (labels[rows, cols] != index).mean() <= 0.05
        crops += frame_crops
    fitter = build_model("ransac", threshold=0.002)
    from greenhouse_vision.datasets import collate_crops

    batch = collate_crops(crops)
    fit = fitter(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(0))
    assert bool(fit.found.all())
    estimates = {}
    for crop, volume in zip(crops, fit.volume.tolist()):
        estimates.setdefault(crop.object_id, []).append(volume)
    errors = [abs(np.median(v) - truth[k]["volume"]) / truth[k]["volume"] for k, v in estimates.items()]
    assert np.median(errors) <= 0.10


def test_cli_and_yield_report(scene, tmp_path, capsys):
    out = tmp_path / "crops"
    args = ["--frames", str(scene), "--boxes", str(scene / "boxes.csv"), "--truth", str(scene / "truth.csv")]
    assert main([*args, "--out", str(out), "--no-progress", "--sensor", "stereo"]) == 0
    assert "3 frames → 42 crops" in capsys.readouterr().out
    crop = load_crop(out / "000001_F03.npz")
    assert crop.sensor == "stereo" and crop.pixels is not None  # the camera kind and the pixel grid travel along
    assert crop.frame_id == "000001" and crop.object_id == "F03" and crop.volume > 0 and crop.colors is not None
    truth = read_truth(scene / "truth.csv")
    assert crop.volume == pytest.approx(truth["F03"]["volume"])
    np.testing.assert_allclose(crop.semiaxes, truth["F03"]["semiaxes"])
    report_dir = tmp_path / "yield"
    code = evaluate.main(
        ["--data", str(out), "--methods", "ransac", "--no-progress", "--yield-report", str(report_dir)]
    )
    assert code == 0
    report = json.loads((report_dir / "yield.json").read_text())["ransac"]
    assert report["total"]["objects"] == 14 and len(report["frames"]) == 3
    assert all(o["frames"] == 3 for o in report["objects"].values())
    assert 0 <= report["total"]["total_rve"] < 0.1
    assert (report_dir / "yield.png").stat().st_size > 0 and "total relative volume error" in capsys.readouterr().out
    assert len(load_crops(out)[0]) == 42


def test_boxes_and_truth_files(tmp_path):
    rows = [{"frame": "000001.png", "x1": 1, "y1": 2, "x2": 10, "y2": 12, "object_id": "A", "class": "tomato"}]
    (tmp_path / "boxes.json").write_text(json.dumps(rows))
    with (tmp_path / "boxes.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    for name in ("boxes.json", "boxes.csv"):
        (box,) = read_boxes(tmp_path / name)["000001"]
        assert (box.x1, box.y2, box.object_id, box.fruit) == (1.0, 12.0, "A", "tomato")
    (tmp_path / "bad.csv").write_text("frame,x1,y1\n0,1,2\n")
    with pytest.raises(ValueError, match="missing \\['x2', 'y2', 'object_id'\\]"):
        read_boxes(tmp_path / "bad.csv")
    (tmp_path / "empty.csv").write_text("frame,x1,y1,x2,y2,object_id\n0,5,5,5,9,A\n")
    with pytest.raises(ValueError, match="empty box"):
        read_boxes(tmp_path / "empty.csv")
    (tmp_path / "truth.csv").write_text("object_id,volume_cm3,axes_mm\nA,100,60 50 40\nB,80,\n")
    truth = read_truth(tmp_path / "truth.csv")
    assert truth["A"]["volume"] == pytest.approx(1e-4) and "semiaxes" not in truth["B"]
    np.testing.assert_allclose(truth["A"]["semiaxes"], [0.03, 0.025, 0.02])


def _folder(tmp_path, with_depth=True, size=(30, 40), depth_size=(30, 40)):
    (tmp_path / "color").mkdir(parents=True)
    (tmp_path / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "color" / "a.png"), np.zeros((*size, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "color" / "b.png"), np.zeros((*size, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth" / "a.png"), np.full(depth_size, 900, np.uint16))
    if with_depth:
        cv2.imwrite(str(tmp_path / "depth" / "b.png"), np.full(depth_size, 900, np.uint16))
    SMALL.to_json(tmp_path / "intrinsic.json")
    return tmp_path


def test_bad_frame_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match="color and .*depth"):
        list(read_frame_folder(tmp_path))
    folder = _folder(tmp_path / "missing", with_depth=False)
    with pytest.raises(ValueError, match="no depth scale"):
        list(read_frame_folder(folder))
    with pytest.raises(ValueError, match=r"1 colour frames have no depth frame .*\['b'\]"):
        list(read_frame_folder(folder, depth_scale=1000))
    folder = _folder(tmp_path / "sizes", depth_size=(15, 20))
    with pytest.raises(ValueError, match="colour 40×30 and depth 20×15 differ"):
        list(read_frame_folder(folder, depth_scale=1000))
    folder = _folder(tmp_path / "ok")
    (folder / "depth" / "a.txt").write_text("a note beside the depth PNG, sorted after it")
    (folder / "depth" / "a.tiff").write_bytes(b"not ours either")
    frames = list(read_frame_folder(folder, depth_scale=1000))
    assert [f.frame_id for f in frames] == ["a", "b"] and (frames[0].depth == 900).all()
    cv2.imwrite(str(folder / "depth" / "b.png"), np.zeros((30, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="single-channel 16-bit"):
        list(read_frame_folder(folder, depth_scale=1000))
    cv2.imwrite(str(folder / "depth" / "b.png"), np.zeros((30, 40), np.uint8))  # one channel, but 8-bit
    with pytest.raises(ValueError, match="single-channel 16-bit PNG, got uint8"):
        list(read_frame_folder(folder, depth_scale=1000))
    with pytest.raises(ValueError, match="intrinsics are for 40×30"):
        RGBDFrame(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10), np.uint16), SMALL, 1000.0)


def test_bad_bag_files(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list(read_bag(tmp_path / "missing.bag"))
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag")
    with pytest.raises(ValueError, match="cannot open it as a RealSense bag"):
        list(read_bag(junk))

    import open3d as o3d

    class ColourOnly:  # a recording without a depth stream
        metadata = type("Metadata", (), {"depth_format": ""})()

        def open(self, path):
            return True

        def close(self):
            pass

    monkeypatch.setattr(o3d.t.io, "RSBagReader", ColourOnly)
    with pytest.raises(ValueError, match="has no Z16 depth stream"):
        list(read_bag(junk))


def test_a_bag_whose_playback_ends_before_its_first_frame_is_opened_again(monkeypatch):
    """Open3D plays a bag back on its own thread and, on a loaded machine, can reach the end before a frame: such
    an open is retried; a bag that never gives a frame is called empty after `BAG_OPEN_ATTEMPTS` opens."""
    import open3d as o3d

    from greenhouse_vision.datasets import rgbd

    opens = []

    class Image:
        def __init__(self, array):
            self.array = array

        def to_legacy(self):
            return self.array

    class Late:  # no frame on the first `late` opens, then two
        late = 1
        metadata = type(
            "Metadata",
            (),
            {
                "depth_format": "Z16",
                "width": 4,
                "height": 3,
                "depth_scale": 1000.0,
                "intrinsics": type(
                    "K", (), {"get_focal_length": lambda self: (5.0, 5.0), "get_principal_point": lambda self: (2, 1)}
                )(),
            },
        )()

        def open(self, path):
            opens.append(path)
            self.left = 0 if len(opens) <= Late.late else 2
            return True

        def is_eof(self):
            return False

        def next_frame(self):
            depth = np.full((3, 4, 1), 800, np.uint16) if self.left else np.zeros((0,), np.uint16)
            self.left -= 1
            return type("RGBD", (), {"depth": Image(depth), "color": Image(np.zeros((3, 4, 3), np.uint8))})()

        def close(self):
            pass

    monkeypatch.setattr(o3d.t.io, "RSBagReader", Late)
    bag = FIXTURES / "tiny.bag"
    frames = list(read_bag(bag))
    assert len(opens) == 2 and [f.frame_id for f in frames] == ["000000", "000001"]
    assert frames[0].depth.shape == (3, 4) and frames[0].intrinsics.fx == 5.0
    opens.clear()
    Late.late = rgbd.BAG_OPEN_ATTEMPTS
    with pytest.raises(ValueError, match=f"no frame with depth could be read \\(opened {rgbd.BAG_OPEN_ATTEMPTS} times"):
        list(read_bag(bag))
    assert len(opens) == rgbd.BAG_OPEN_ATTEMPTS


def test_real_bag_recording():
    """A 64×48 RealSense recording (scripts/make_test_bag.py): a red 16×16 square at 0.8 m before a 1.2 m board."""
    frames = list(read_bag(FIXTURES / "tiny.bag"))
    assert len(frames) >= 1
    frame = frames[0]
    assert frame.shape == (48, 64) and frame.intrinsics.fx == pytest.approx(50.0)
    assert frame.depth_scale == pytest.approx(1000.0, rel=1e-4)
    points = frame.point_map()
    np.testing.assert_allclose(points[16:32, 24:40, 2], 0.8, atol=1e-3)
    np.testing.assert_allclose(points[0, 0, 2], 1.2, atol=1e-3)
    red = ColourMask(ranges=(((0, 120, 80), (10, 255, 255)),), min_area=20, fruit="tomato")
    (crop,), _ = crop_colour(frame, red, CropSettings(min_points=9))
    assert len(crop.points) == 256 and crop.fruit == "tomato"


def test_bad_settings():
    with pytest.raises(ValueError, match="valid separations"):
        CropSettings("dbscan")
    with pytest.raises(ValueError, match="min_points must be"):
        CropSettings(min_points=3)


# ------------------------------------------------------------------ back-projection by hand, scales other than 1000

ODD = Intrinsics(6, 4, 40.0, 80.0, 2.25, 1.0)  # fx ≠ fy, principal point off the centre


def test_point_map_back_projects_known_pixels_at_any_depth_scale():
    depth = np.zeros((4, 6), np.uint16)
    depth[3, 5] = 2000  # 2000 units at 4000 units/m (0.25 mm, an L515's scale) = 0.5 m
    depth[0, 0] = 4000  # 1.0 m
    depth[1, 2] = 6000  # 1.5 m: exactly at the truncation, kept
    depth[2, 1] = 6004  # 1.501 m: beyond it, dropped
    frame = RGBDFrame(np.zeros((4, 6, 3), np.uint8), depth, ODD, 4000.0)
    points = frame.point_map(truncation=1.5)
    assert points.shape == (4, 6, 3) and points.dtype == np.float32
    np.testing.assert_allclose(points[3, 5], [(5 - 2.25) / 40 * 0.5, (3 - 1.0) / 80 * 0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(points[0, 0], [(0 - 2.25) / 40, (0 - 1.0) / 80, 1.0], rtol=1e-6)
    np.testing.assert_allclose(points[1, 2], [(2 - 2.25) / 40 * 1.5, 0.0, 1.5], rtol=1e-6, atol=1e-9)
    valid = np.isfinite(points).all(-1)
    assert valid.sum() == 3 and not valid[2, 1] and not valid[0, 1]  # beyond truncation; no reading (0)
    assert np.isnan(points[~valid]).all()  # every coordinate of a missing point, not only z
    # the same frame at the default truncation: 1.501 m is dropped too; a longer one keeps it
    assert np.isfinite(frame.point_map()[..., 2]).sum() == 3
    assert np.isfinite(frame.point_map(truncation=2.0)[2, 1]).all()
    # 1000 units/m reads the same raw values as four times further away
    far = RGBDFrame(np.zeros((4, 6, 3), np.uint8), depth, ODD, 1000.0).point_map(truncation=10.0)
    np.testing.assert_allclose(far[3, 5], 4 * points[3, 5], rtol=1e-6)


def test_frame_checks_its_images_and_scale():
    color, depth = np.zeros((4, 6, 3), np.uint8), np.zeros((4, 6), np.uint16)
    with pytest.raises(ValueError, match=r"frame x: colour must be \(H, W, 3\) RGB, got \(4, 6\)"):
        RGBDFrame(depth.astype(np.uint8), depth, ODD, 1000.0, "x")
    with pytest.raises(ValueError, match=r"depth must be \(H, W\), got \(4, 6, 3\)"):
        RGBDFrame(color, color.astype(np.uint16), ODD, 1000.0)
    with pytest.raises(ValueError, match="colour 6×4 and depth 4×6 differ"):
        RGBDFrame(color, depth.T.copy(), ODD, 1000.0)
    for scale in (0.0, -1000.0, None):
        with pytest.raises(ValueError, match="depth_scale must be positive"):
            RGBDFrame(color, depth, ODD, scale)
    assert RGBDFrame(color, depth, ODD, 1e-3).shape == (4, 6)


def test_frame_folder_depth_scale_from_the_file_or_the_caller(tmp_path):
    folder = _folder(tmp_path / "f")  # depth PNGs hold 900 everywhere
    SMALL.to_json(folder / "intrinsic.json", depth_scale=1500.0)
    (frame, _) = read_frame_folder(folder)
    assert frame.depth_scale == 1500.0
    np.testing.assert_allclose(frame.point_map()[..., 2], 0.6, rtol=1e-6)  # 900 / 1500
    (frame, _) = read_frame_folder(folder, depth_scale=500.0)  # the caller's wins: 1.8 m, beyond 1.5 m
    assert frame.depth_scale == 500.0 and np.isnan(frame.point_map()).all()
    other = tmp_path / "elsewhere.json"
    camera = Intrinsics(40, 30, 30.0, 30.0, 0.0, 0.0)
    camera.to_json(other, depth_scale=900.0)
    (frame, _) = read_frame_folder(folder, intrinsics=other)
    assert frame.intrinsics == camera and frame.depth_scale == 900.0
    np.testing.assert_allclose(frame.point_map()[10, 20], [20 / 30, 10 / 30, 1.0], rtol=1e-6)


def test_intrinsics_from_bag_metadata_and_without_a_scale(tmp_path):
    path = tmp_path / "bag.json"
    matrix = [61.0, 0.0, 0.0, 0.0, 62.0, 0.0, 31.5, 23.5, 1.0]
    path.write_text(
        json.dumps({"intrinsic": {"width": 64, "height": 48, "intrinsic_matrix": matrix}, "depth_scale": 999.5})
    )
    intrinsics, scale = read_intrinsics(path)
    assert intrinsics == Intrinsics(64, 48, 61.0, 62.0, 31.5, 23.5) and scale == 999.5
    path.write_text(json.dumps({"width": 64, "height": 48, "intrinsic_matrix": matrix}))
    assert read_intrinsics(path)[1] is None
    for fx, fy in ((61.0, -62.0), (-61.0, 62.0), (0.0, 62.0), (61.0, 0.0)):
        bad = [fx, 0.0, 0.0, 0.0, fy, 0.0, 31.5, 23.5, 1.0]
        path.write_text(json.dumps({"width": 64, "height": 48, "intrinsic_matrix": bad}))
        with pytest.raises(ValueError, match=f"focal lengths must be positive, got fx={fx}, fy={fy}"):
            read_intrinsics(path)
    tiny = [0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 31.5, 23.5, 1.0]  # odd but positive: accepted
    path.write_text(json.dumps({"width": 64, "height": 48, "intrinsic_matrix": tiny}))
    assert read_intrinsics(path)[0].fx == 0.5


def test_a_scene_through_the_d435_model(tmp_path):
    """The ideal D435 model gives the clean ray-cast depth; the typical one its artefacts (holes, flying pixels at
    the fruit's edges), on the same scene and labels."""
    spec = SceneSpec(count=3, frames=1, seed=5, leaves=1)
    clean = render_scene(tmp_path / "clean", replace(spec, noise_k=0.0, dropout=0.0))
    ideal = render_scene(tmp_path / "ideal", replace(spec, sensor=D435().scaled(0)))
    typical = render_scene(tmp_path / "typical", replace(spec, sensor=D435()))
    read = lambda folder, kind: cv2.imread(str(folder / kind / "000000.png"), cv2.IMREAD_UNCHANGED).astype(int)  # noqa: E731
    assert np.array_equal(read(clean, "labels"), read(typical, "labels"))
    assert np.abs(read(ideal, "depth") - read(clean, "depth")).max() <= 1  # 1 mm: the disparity round trip
    depth, labels = read(typical, "depth"), read(clean, "labels") - 2
    fruit = labels >= 0
    assert 0 < (depth[fruit] == 0).mean() < 0.3  # holes, shadow and grazing loss on the fruit, not everywhere
    error = np.abs(depth - read(clean, "depth"))[fruit & (depth > 0)]
    assert np.median(error) <= 3 and error.max() > 20  # millimetres: noise about 2 mm, tails and flying pixels

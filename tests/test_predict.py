"""``load(...).predict(x)`` and ``gv-predict`` on every documented input form (fitters here; trained models in
tests/export/test_predict_models.py)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from greenhouse_vision import load
from greenhouse_vision import predict as predict_cli
from greenhouse_vision.api import MildewResult, VolumeResult
from greenhouse_vision.datasets import Crop, save_crop
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.datasets.synthetic.scene import SceneSpec, render_scene


@pytest.fixture(scope="module")
def crops():
    return [generate_crop(named_set("noisy_segment"), 0, i) for i in range(3)]


@pytest.fixture
def crop_folder(tmp_path, crops):
    folder = tmp_path / "crops"
    for i, crop in enumerate(crops):
        save_crop(folder / f"c{i}.npz", crop)
    save_crop(folder / "sub" / "tiny.npz", Crop(points=np.zeros((4, 3))))
    (folder / "sub" / "broken.npz").write_bytes(b"not a zip")
    return folder


def test_every_input_form_gives_one_result_per_item(crop_folder, crops):
    model = load("ransac", threshold=0.0005)
    assert model.task == "volume"
    by_folder = {Path(r.source).name: r for r in model.predict(crop_folder)}
    assert sorted(by_folder) == ["broken.npz", "c0.npz", "c1.npz", "c2.npz", "tiny.npz"]
    assert by_folder["tiny.npz"].found is False and "fewer than 9" in by_folder["tiny.npz"].reason
    assert by_folder["broken.npz"].found is False and "unreadable" in by_folder["broken.npz"].reason
    for i, crop in enumerate(crops):
        result = by_folder[f"c{i}.npz"]
        assert isinstance(result, VolumeResult) and result.found
        assert abs(result.volume_cm3 - crop.volume * 1e6) / (crop.volume * 1e6) < 0.1
        assert len(result.semiaxes_mm) == 3 and result.semiaxes_mm[0] >= result.semiaxes_mm[-1]
    one_path = model.predict(str(crop_folder / "c0.npz"))  # a path given as str is a path, not a number
    as_paths = model.predict([crop_folder / "c0.npz", str(crop_folder / "c1.npz")])
    one_array = model.predict(np.load(crop_folder / "c0.npz")["points"])
    arrays = model.predict([np.asarray(c.points) for c in crops])
    assert len(one_path) == len(one_array) == 1 and len(as_paths) == 2 and len(arrays) == 3
    # each crop's randomness is its own: alone or with the folder, the same fit
    assert one_path[0].volume_cm3 == pytest.approx(by_folder["c0.npz"].volume_cm3, rel=1e-9)
    assert one_array[0].volume_cm3 == pytest.approx(one_path[0].volume_cm3, rel=1e-9)
    width = max(len(c.points) for c in crops)
    batch = np.stack([np.resize(np.asarray(c.points), (width, 3)) for c in crops])
    assert len(model.predict(batch)) == 3
    row = one_path[0].to_dict()
    assert set(row) >= {"source", "found", "volume_cm3", "semiaxes_mm", "reason"} and isinstance(
        row["semiaxes_mm"], str
    )


def test_units_and_bad_arrays_are_reported_per_item(crops):
    model = load("llsq")
    in_mm = np.asarray(crops[0].points) * 1000
    flat = np.zeros((20, 2))
    results = model.predict([in_mm, flat])
    assert results[0].found is False and "millimetres" in results[0].reason and results[0].volume_cm3 is None
    assert results[1].found is False and "shape (N, 3)" in results[1].reason


def test_load_refuses_unknown_models_with_the_closest_name(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'ransac'"):
        load("ransca")
    (tmp_path / "weights.txt").write_text("x")
    with pytest.raises(ValueError, match="not a model file"):
        load(tmp_path / "weights.txt")


def test_cli_writes_rows_and_prints_a_table(crop_folder, tmp_path, capsys):
    out = tmp_path / "out"
    assert predict_cli.main(["--model", "ransac", str(crop_folder), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| c0.npz | yes |" in printed and "3 of 5 crops with a volume" in printed
    rows = list(csv.DictReader((out / "predictions.csv").open()))
    assert len(rows) == 5 and {r["found"] for r in rows} == {"True", "False"}
    assert len(json.loads((out / "predictions.json").read_text())) == 5


def test_cli_on_an_rgbd_capture_gives_a_yield_table(tmp_path, capsys):
    scene = render_scene(tmp_path / "scene", SceneSpec(count=4, frames=2, seed=3))
    out = tmp_path / "out"
    args = ["--model", "ransac", str(scene), "--boxes", str(scene / "boxes.csv"), "--truth", str(scene / "truth.csv")]
    assert predict_cli.main([*args, "--threshold", "0.0015", "--out", str(out), "--no-progress"]) == 0
    rows = json.loads((out / "predictions.json").read_text())
    assert len(rows) == 8 and sum(r["found"] for r in rows) >= 6  # 4 fruit × 2 frames
    report = json.loads((out / "yield.json").read_text())
    objects = next(iter(report.values()))["objects"]
    assert len(objects) == 4 and all(o["frames"] == 2 for o in objects.values())
    assert "total" in capsys.readouterr().out.lower()


def test_cli_takes_the_fitters_flags(crop_folder, tmp_path, monkeypatch, capsys):
    """gv-predict has gv-evaluate's ransac flags; only the ones given reach load() (so a calibration's stored
    settings stand for the rest), and a trained model refuses them in one line."""
    from greenhouse_vision import api

    parse = predict_cli.parse_args
    assert predict_cli._fitter_options(parse(["--model", "ransac", "x"])) == {}
    given = parse(["--model", "ransac", "x", "--fruit", "tomato", "--restarts", "2", "--grazing", "0", "--no-segment"])
    assert predict_cli._fitter_options(given) == {"fruit": "tomato", "restarts": 2, "grazing": 0.0, "segment": False}
    by_set = parse(["--model", "ransac", "x", "--set", "fitter.free_space=none", "fitter.fruit=apple"])
    assert predict_cli._fitter_options(by_set) == {"free_space": None, "fruit": "apple"}
    with pytest.raises(SystemExit):
        parse(["--model", "ransac", "x", "--set", "fitter.fruit=melon"])
    assert "fitter.fruit must be one of" in capsys.readouterr().err
    seen = {}
    real_load = api.load

    def spy(model, **kwargs):
        seen.update(kwargs)
        return real_load(model, **kwargs)

    monkeypatch.setattr(api, "load", spy)
    args = ["--model", "ransac", str(crop_folder), "--fruit", "tomato", "--out", str(tmp_path / "o"), "--no-progress"]
    assert predict_cli.main(args) == 0 and seen == {"fruit": "tomato"}
    code = predict_cli.main(["--model", str(tmp_path / "m.onnx"), str(crop_folder), "--fruit", "apple"])
    assert code == 2 and "--fruit: settings of the ransac fitter" in capsys.readouterr().err


def test_cli_user_errors_are_one_line_and_exit_2(crop_folder, tmp_path, capsys):
    cases = [
        (["--model", "ransca", str(crop_folder)], "did you mean 'ransac'"),
        (["--model", "ransac", str(tmp_path / "nowhere")], "does not exist"),
        (["--model", "ransac", str(crop_folder), "--out", str(crop_folder / "c0.npz")], "is a file"),
    ]
    scene = render_scene(tmp_path / "scene", SceneSpec(count=2, frames=1, seed=4))
    cases.append((["--model", "ransac", str(scene)], "give --boxes"))
    for argv, message in cases:
        assert predict_cli.main([*argv, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("module", ["train", "evaluate", "predict", "export_cli"])
def test_help_imports_neither_torch_nor_lightning(module):
    probe = (
        "import sys\n"
        f"from greenhouse_vision.{module} import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = sorted({'torch', 'lightning'} & set(sys.modules))\n"
        "print('HEAVY', heavy)\n"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "usage:" in result.stdout and "HEAVY []" in result.stdout


def test_image_results_are_typed():
    result = MildewResult("leaf.jpg", 0.8, True, "powdery_mildew", 0.6)
    assert result.to_dict() == {
        "source": "leaf.jpg",
        "p_mildew": 0.8,
        "mildew": True,
        "label": "powdery_mildew",
        "threshold": 0.6,
        "reason": None,
        "frame": None,
        "box": None,
        "resize": None,
    }
    tile = MildewResult("f.png#tile1", 0.2, False, "healthy", 0.5, None, "f.png", [840, 0, 1920, 1080], None)
    assert tile.to_dict()["box"] == "840 0 1920 1080" and tile.to_dict()["frame"] == "f.png"


def test_point_cloud_crops_and_a_bag_recording(tmp_path, crops):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(crops[0].points)))
    o3d.io.write_point_cloud(str(tmp_path / "fruit.ply"), cloud)
    (result,) = load("ransac", threshold=0.0005).predict(tmp_path / "fruit.ply")
    assert result.found and abs(result.volume_cm3 / (crops[0].volume * 1e6) - 1) < 0.1
    red = tmp_path / "red.yaml"
    red.write_text("ranges: [[[0, 120, 80], [10, 255, 255]]]\nmin_area: 20\nfruit: tomato\n")
    bag = Path(__file__).parent / "fixtures" / "tiny.bag"
    out = tmp_path / "bag"
    assert (
        predict_cli.main(["--model", "ransac", str(bag), "--colour", str(red), "--out", str(out), "--no-progress"]) == 0
    )
    rows = json.loads((out / "predictions.json").read_text())
    assert rows and rows[0]["num_points"] == 256  # the red square: a flat patch, so no ellipsoid, with a reason
    assert rows[0]["found"] is False and "no ellipsoid passes the shape and size filters" in rows[0]["reason"]


def test_a_photo_given_as_labels_is_a_clear_error(tmp_path, capsys):
    from greenhouse_vision import evaluate

    photo = tmp_path / "leaf.jpg"
    photo.write_bytes(b"\xff\xd8\xff\xe0 not utf-8 \xff")
    ckpt = tmp_path / "model.ckpt"
    import torch

    torch.save({"state_dict": {}, "hyper_parameters": {"task": "mildew", "model": {"name": "yolov8n_cls"}}}, ckpt)
    assert evaluate.main(["--classifier", str(ckpt), "--images", str(photo)]) == 2
    err = capsys.readouterr().err
    assert "not a labels .csv" in err and "gv-predict" in err and "Traceback" not in err


def test_cli_depth_scale_overrides_the_captures_own(tmp_path):
    # the rendered capture's intrinsic.json says 1000 units per metre; --depth-scale 2000 reads the same PNGs as
    # half as far away, so every crop's median depth halves (and would be wrong by 8× in volume)
    scene = render_scene(tmp_path / "scene", SceneSpec(count=3, frames=1, seed=4))
    distances = {}
    for scale in (None, "2000"):
        out = tmp_path / f"out{scale}"
        args = ["--model", "ransac", str(scene), "--boxes", str(scene / "boxes.csv"), "--no-progress"]
        assert predict_cli.main([*args, *(["--depth-scale", scale] if scale else []), "--out", str(out)]) == 0
        rows = json.loads((out / "predictions.json").read_text())
        assert len(rows) == 3 and {Path(r["source"]).parent.parent for r in rows} == {out / "crops"}
        distances[scale] = sorted(float(np.median(np.load(r["source"])["points"][:, 2])) for r in rows)
    assert 0.3 < distances[None][0] and distances[None][-1] < 1.5
    np.testing.assert_allclose(distances["2000"], np.array(distances[None]) / 2, rtol=0.02)


def test_an_unwritable_out_is_refused_before_any_work(crop_folder, tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    import greenhouse_vision.api as api

    monkeypatch.setattr(api, "load", lambda *a, **k: pytest.fail("the model was loaded"))
    code = predict_cli.main(["--model", "ransac", str(crop_folder), "--out", str(blocker / "pred"), "--no-progress"])
    assert code == 2 and "--out" in (err := capsys.readouterr().err) and "cannot be written" in err


def test_captures_never_mix_with_an_earlier_run_or_with_each_other(tmp_path):
    """A reused --out kept the crops an earlier run cut (8 reported for 4 cut); two captures named alike wrote
    into one folder (16 rows for 8 crops)."""
    rows_a, rows_b = tmp_path / "rowA" / "scene", tmp_path / "rowB" / "scene"
    for root, seed in ((rows_a, 4), (rows_b, 5)):
        render_scene(root, SceneSpec(count=2, frames=2, seed=seed))
    out = tmp_path / "out"
    base = ["--model", "ransac", "--no-progress", "--out", str(out)]
    assert predict_cli.main([*base, str(rows_a), "--boxes", str(rows_a / "boxes.csv")]) == 0
    assert len(json.loads((out / "predictions.json").read_text())) == 4  # 2 fruit × 2 frames
    boxes = (rows_a / "boxes.csv").read_text().splitlines()
    first_frame = [boxes[0]] + [line for line in boxes[1:] if line.split(",")[0] == boxes[1].split(",")[0]]
    (tmp_path / "one_frame.csv").write_text("\n".join(first_frame) + "\n")
    assert predict_cli.main([*base, str(rows_a), "--boxes", str(tmp_path / "one_frame.csv")]) == 0
    assert len(json.loads((out / "predictions.json").read_text())) == 2  # this run's crops only
    both = tmp_path / "both.csv"  # the two captures' boxes (their frame ids are alike)
    both.write_text((rows_a / "boxes.csv").read_text())
    assert predict_cli.main([*base, str(rows_a), str(rows_b), "--boxes", str(both)]) == 0
    rows = json.loads((out / "predictions.json").read_text())
    folders = {Path(r["source"]).parent.name for r in rows}
    assert folders == {"rowA_scene", "rowB_scene"} and len(rows) == 8
    assert len({r["source"] for r in rows}) == 8


def test_an_empty_path_is_refused_not_the_current_folder_scanned(tmp_path, monkeypatch, capsys):
    from greenhouse_vision import load, predict

    monkeypatch.chdir(tmp_path)  # a folder whose crops a blank path would otherwise pick up
    np.savez(tmp_path / "here.npz", points=np.random.default_rng(0).normal(0, 0.02, (50, 3)) + [0, 0, 0.8])
    with pytest.raises(ValueError, match="an empty path"):
        load("ransac").predict("")
    assert predict.main(["--model", "ransac", "", "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "an empty SOURCE" in capsys.readouterr().err

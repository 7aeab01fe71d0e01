"""``load(...).predict`` and ``gv-predict`` on trained models: a .ckpt (torch) and its .onnx (runtime) agree on
every input form, and the .onnx path never imports torch."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from greenhouse_vision import load
from greenhouse_vision import predict as predict_cli
from greenhouse_vision.datasets import Crop, save_crop
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.datasets.synthetic.scene import SceneSpec, render_scene

pytestmark = pytest.mark.slow  # trains and exports models (session fixtures)


@pytest.fixture(scope="module")
def crop_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("predict_crops")
    for i in range(5):
        save_crop(folder / f"c{i}.npz", generate_crop(named_set("realsense_segment"), 0, i))
    save_crop(folder / "tiny.npz", Crop(points=np.zeros((5, 3))))
    return folder


def test_checkpoint_and_onnx_regressors_agree_on_crops(volume_checkpoint, volume_onnx, crop_folder):
    torch_model, onnx_model = load(volume_checkpoint), load(volume_onnx[1].path)
    assert torch_model.task == onnx_model.task == "volume"
    import open3d as o3d

    ply = crop_folder.parent / "c2.ply"
    o3d.io.write_point_cloud(
        str(ply),
        o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(np.load(crop_folder / "c2.npz")["points"].astype(np.float64))
        ),
    )
    for source in (crop_folder, str(crop_folder / "c0.npz"), [np.load(crop_folder / "c1.npz")["points"]], ply):
        a, b = torch_model.predict(source), onnx_model.predict(source)
        assert [r.found for r in a] == [r.found for r in b] and len(a) >= 1
        for x, y in zip(a, b):
            if x.found:
                assert x.volume_cm3 == pytest.approx(y.volume_cm3, rel=1e-4)
                assert x.semiaxes_mm == pytest.approx(y.semiaxes_mm, rel=1e-4)
    tiny = [r for r in torch_model.predict(crop_folder) if r.source.endswith("tiny.npz")][0]
    assert not tiny.found and "fewer than 9" in tiny.reason


@pytest.fixture(scope="module")
def photos(leaf_folder):
    """The synthetic leaves' folder (the fixture gives its labels.csv) and its photos."""
    folder = leaf_folder.parent if leaf_folder.is_file() else leaf_folder
    return folder, sorted(p for p in folder.rglob("*") if p.suffix in (".jpg", ".png"))


def test_checkpoint_and_onnx_classifiers_agree_on_photos(mildew_checkpoint, mildew_onnx, photos):
    torch_model, onnx_model = load(mildew_checkpoint), load(mildew_onnx[1].path)
    leaf_folder, photos = photos
    import cv2

    from greenhouse_vision.preprocess import read_image

    photo = read_image(photos[0])
    shaped = [cv2.resize(photo, (w, h)) for h, w in ((240, 320), (180, 320), (320, 240))]  # 4:3, 16:9, portrait
    assert torch_model.trained.hparams["resize"] == onnx_model.runtime.resize == "letterbox"
    for source in (leaf_folder, str(photos[0]), [photos[1], read_image(photos[2])], shaped):
        a, b = torch_model.predict(source), onnx_model.predict(source)
        assert len(a) == len(b) >= 1
        for x, y in zip(a, b):
            assert x.p_mildew == pytest.approx(y.p_mildew, abs=1e-4)
            assert x.mildew == (np.float32(x.p_mildew) >= np.float32(x.threshold))
            assert x.label in ("healthy", "powdery_mildew")  # (torch and onnxruntime may round p apart)
    assert torch_model.threshold == onnx_model.threshold


def test_cli_on_photos_and_on_a_capture_with_trained_models(
    mildew_onnx, volume_checkpoint, volume_onnx, leaf_folder, tmp_path
):
    out = tmp_path / "photos"
    assert (
        predict_cli.main(["--model", str(mildew_onnx[1].path), str(leaf_folder), "--out", str(out), "--no-progress"])
        == 0
    )
    rows = json.loads((out / "predictions.json").read_text())
    assert len(rows) == 24 and all(0 <= r["p_mildew"] <= 1 for r in rows)
    scene = render_scene(tmp_path / "scene", SceneSpec(count=3, frames=2, seed=5))
    out = tmp_path / "capture"
    argv = ["--model", str(volume_checkpoint), str(scene), "--boxes", str(scene / "boxes.csv"), "--out", str(out)]
    assert predict_cli.main([*argv, "--no-progress"]) == 0
    by_torch = json.loads((out / "predictions.json").read_text())
    assert len(by_torch) == 6 and (out / "yield.json").is_file()
    argv[1], out = str(volume_onnx[1].path), tmp_path / "capture_onnx"
    assert predict_cli.main([*argv[:-1], str(out), "--no-progress"]) == 0
    by_onnx = json.loads((out / "predictions.json").read_text())
    assert [r["volume_cm3"] for r in by_onnx] == pytest.approx([r["volume_cm3"] for r in by_torch], rel=1e-4)
    red = tmp_path / "red.yaml"
    red.write_text("ranges: [[[0, 120, 80], [10, 255, 255]]]\nmin_area: 20\nfruit: tomato\n")
    bag = Path(__file__).parents[1] / "fixtures" / "tiny.bag"
    volumes = []
    for model in (volume_checkpoint, volume_onnx[1].path):  # a RealSense .bag, through torch and the runtime
        out = tmp_path / f"bag_{Path(model).suffix[1:]}"
        argv = ["--model", str(model), str(bag), "--colour", str(red), "--out", str(out), "--no-progress"]
        assert predict_cli.main(argv) == 0
        rows = json.loads((out / "predictions.json").read_text())
        volumes.append({Path(r["source"]).name: r["volume_cm3"] for r in rows})
    # Open3D's bag reader hands out a varying number of frames per open (its playback is threaded): compare the
    # crops both runs got
    shared = sorted(set(volumes[0]) & set(volumes[1]))
    assert shared and [volumes[0][k] for k in shared] == pytest.approx([volumes[1][k] for k in shared], rel=1e-4)


def test_onnx_models_predict_without_torch(volume_onnx, mildew_onnx, crop_folder, photos, tmp_path):
    photo = photos[1][0]
    probe = f"""
import json, sys
sys.modules["torch"] = None  # any torch import now fails
from greenhouse_vision import load
volume = load({str(volume_onnx[1].path)!r}).predict({str(crop_folder / "c0.npz")!r})
mildew = load({str(mildew_onnx[1].path)!r}).predict({str(photo)!r})
loaded = sys.modules.get("torch") is not None
print(json.dumps({{"volume": volume[0].volume_cm3, "p": mildew[0].p_mildew, "torch": loaded}}))
"""
    run = dict(capture_output=True, text=True, cwd=tmp_path, timeout=120)
    result = subprocess.run([sys.executable, "-c", probe], **run)
    assert result.returncode == 0, result.stderr
    got = json.loads(result.stdout.strip().splitlines()[-1])
    assert got["volume"] > 0 and 0 <= got["p"] <= 1 and got["torch"] is False

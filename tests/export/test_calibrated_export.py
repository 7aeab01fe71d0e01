"""A calibration stored in the ONNX metadata: the torch-free runtime's intervals match the checkpoint's through
the Python API, and ``load(model.onnx)`` uses them without being told."""

import numpy as np
import pytest

from greenhouse_vision import export_cli, load
from greenhouse_vision.calibration_files import save_calibrations
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.export.runtime import load as load_runtime
from greenhouse_vision.trainers.calibration import calibrate
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops

pytestmark = pytest.mark.slow  # trains and exports models (session fixtures)


@pytest.fixture(scope="module")
def calibrated(volume_checkpoint, tmp_path_factory):
    spec = named_set("realsense_segment")
    crops = [generate_crop(spec, 1, i) for i in range(40)]
    rows = evaluate_crops(crops, build_methods(f"tiny={volume_checkpoint}"), progress=False)
    folder = tmp_path_factory.mktemp("calibrated")
    path = save_calibrations(calibrate(rows), folder / "cal.json")
    onnx = folder / "calibrated.onnx"
    code = export_cli.main(["onnx", "--ckpt", str(volume_checkpoint), "--out", str(onnx), "--calibration", str(path)])
    assert code == 0
    return path, onnx, [generate_crop(spec, 2, i).points for i in range(6)]


def test_the_runtime_gives_the_checkpoints_intervals(calibrated, volume_checkpoint):
    path, onnx, crops = calibrated
    runtime = load_runtime(onnx)
    assert runtime.calibration is not None and runtime.calibration.method == "tiny"
    assert "log_scale" in runtime.calibration.features  # the uncertainty head's output, read from the ONNX graph
    bounds = runtime.intervals(crops)
    torch_results = load(volume_checkpoint, calibration=path).predict(crops)
    for i, result in enumerate(torch_results):
        assert bounds["volume"][i] * 1e6 == pytest.approx(result.volume_cm3, rel=1e-4)
        assert bounds["lower"][i] * 1e6 == pytest.approx(result.lower_cm3, rel=1e-4)
        assert bounds["upper"][i] * 1e6 == pytest.approx(result.upper_cm3, rel=1e-4)
        assert bounds["lower"][i] < bounds["calibrated"][i] < bounds["upper"][i]
    # load(model.onnx) reads the stored calibration by itself
    (first,) = load(onnx).predict(crops[0])
    assert first.lower_cm3 == pytest.approx(bounds["lower"][0] * 1e6, rel=1e-6)


def test_files_without_a_calibration_say_how_to_add_one(volume_onnx, mildew_checkpoint, calibrated, tmp_path, capsys):
    _, result = volume_onnx
    with pytest.raises(ValueError, match="gv-export onnx --calibration"):
        load_runtime(result.path).intervals(np.zeros((20, 3)) + [0, 0, 0.5])
    (plain,) = load(result.path).predict(calibrated[2][0])
    assert plain.lower_cm3 is None
    out = tmp_path / "m.onnx"
    args = ["onnx", "--ckpt", str(mildew_checkpoint), "--out", str(out), "--calibration", str(calibrated[0])]
    assert export_cli.main(args) == 2
    assert "applies to volume models" in capsys.readouterr().err


@pytest.fixture(scope="module")
def ensemble(volume_checkpoint, tmp_path_factory):
    """A calibration of ransac + the tiny regressor together (so with an ensemble entry)."""
    spec = named_set("realsense_segment")
    crops = [generate_crop(spec, 1, i) for i in range(40)]
    rows = evaluate_crops(crops, build_methods(f"ransac,tiny={volume_checkpoint}", iterations=200), progress=False)
    return save_calibrations(calibrate(rows), tmp_path_factory.mktemp("ensemble") / "ensemble.json")


def test_the_ensemble_runs_on_the_robot_without_torch(ensemble, calibrated, tmp_path):
    """ransac + the regressor, weighted by their calibrated errors: the fitter (numpy), the regressor as its ONNX
    file, in a process where torch cannot be imported — the same numbers as in a process with torch."""
    import json
    import subprocess
    import sys

    path, onnx, test_crops = ensemble, calibrated[1], calibrated[2]
    for i, crop in enumerate(test_crops):
        np.save(tmp_path / f"c{i}.npy", crop)
    settings = dict(calibration=path, members={"tiny": onnx}, num_hypotheses=200)
    expected = load("ensemble", **settings).predict(test_crops)
    assert all(r.found for r in expected)
    probe = f"""
import json, sys
import numpy as np
sys.modules["torch"] = None  # any torch import now fails
from greenhouse_vision import load
model = load("ensemble", calibration={str(path)!r}, members={{"tiny": {str(onnx)!r}}}, num_hypotheses=200)
crops = [np.load({str(tmp_path)!r} + f"/c{{i}}.npy") for i in range({len(test_crops)})]
rows = [r.to_dict() for r in model.predict(crops)]
print(json.dumps({{"rows": rows, "torch": sys.modules.get("torch") is not None}}))
"""
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    got = json.loads(result.stdout.strip().splitlines()[-1])
    assert got["torch"] is False
    for row, want in zip(got["rows"], expected):
        assert row["found"] and want.lower_cm3 < row["volume_cm3"] < want.upper_cm3
        for key in ("volume_cm3", "lower_cm3", "upper_cm3", "volume_std_cm3"):
            assert row[key] == pytest.approx(getattr(want, key), rel=1e-6), key


def test_the_harness_times_the_torch_free_ensemble_per_depth_frame(ensemble, calibrated, tmp_path, capsys):
    from greenhouse_vision.bench import bench, format_markdown, load_profile

    onnx = calibrated[1]
    report = bench([onnx], load_profile("profiles/robot_laptop"), warmup=0, runs=2, ensemble=ensemble,
                   members={"tiny": onnx}, progress=lambda *_: None)  # fmt: skip
    entry = report["models"][-1]
    assert entry["name"] == "ensemble" and set(entry["timings"]) == {"1", "14"}
    assert "ransac (numpy)" in entry["input"] and "torch not importable" in entry["input"]
    assert entry["timings"]["14"]["batch"] == 14 and entry["timings"]["14"]["mean_ms"] > 0
    (verdict,) = entry["verdicts"]
    assert verdict["budget"] == "≥ 10 depth frames/s (14 crops each)"
    assert verdict["verdict"].startswith(("PASS", "FAIL"))
    assert verdict["measured"] == pytest.approx(1e3 / entry["timings"]["14"]["mean_ms"])
    assert "| ensemble |" in format_markdown(report)
    args = ["bench", str(onnx), "--member", f"tiny={onnx}"]
    assert export_cli.main(args) == 2 and "with --ensemble" in capsys.readouterr().err
    assert export_cli.main(["bench", str(onnx), "--ensemble", str(ensemble), "--member", "tiny"]) == 2

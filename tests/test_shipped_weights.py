"""The weights that ship with the package (greenhouse_vision/weights/, `make weights`): they load with today's model
code, by name and with no path, and reproduce their model card's check set."""

import json
import math

import numpy as np
import pytest

from greenhouse_vision.resources import file_sha256, shipped, weights_dir

FIXTURE = __import__("pathlib").Path(__file__).parent / "fixtures" / "shipped_check.npz"


@pytest.fixture(scope="module")
def card():
    return json.loads((weights_dir() / "card.json").read_text())


@pytest.fixture(scope="module")
def check_crops():
    with np.load(FIXTURE) as data:
        crops = [data[f"crop_{i}"] for i in range(sum(1 for k in data.files if k.startswith("crop_")))]
        return crops, data["truth_cm3"]


def _volumes(results):
    return [r.volume_cm3 if r.found else None for r in results]


def _close(got, expected, rel):
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert (a is None) == (b is None)
        if a is not None:
            assert a == pytest.approx(b, rel=rel)


def test_every_shipped_file_is_there_and_the_wheel_stays_small():
    total = 0
    for kind in ("ckpt", "onnx", "calibration", "card"):
        total += shipped("pointnet2", kind).stat().st_size
    assert total < 6 * 2**20  # what the wheel adds (docs/results.md says how much)
    with pytest.raises(ValueError, match="no shipped model 'yolo'"):
        shipped("yolo", "onnx")


def test_the_checkpoint_loads_with_todays_code_and_reproduces_its_card(card, check_crops):
    """load() loads the state dict strictly: a change to the model code that breaks these weights fails here."""
    from greenhouse_vision.api import load

    crops, truth = check_crops
    assert np.allclose(truth, card["check"]["truth_cm3"])
    model = load("pointnet2")  # no path: the shipped checkpoint (torch is here)
    assert model.name.endswith("pointnet2.ckpt")
    _close(_volumes(model.predict(crops)), card["check"]["pointnet2_ckpt_cm3"], rel=1e-4)
    assert model.calibration is not None  # its validation-split calibration travels with it


def test_the_onnx_export_runs_torch_free_and_agrees(card, check_crops):
    from greenhouse_vision.api import load
    from greenhouse_vision.export import runtime

    crops, _ = check_crops
    onnx = load("pointnet2", threads=1)  # the runtime's settings: the shipped ONNX file
    assert onnx.name.endswith("pointnet2.onnx")
    _close(_volumes(onnx.predict(crops)), card["check"]["pointnet2_onnx_cm3"], rel=1e-4)
    _close(card["check"]["pointnet2_onnx_cm3"], card["check"]["pointnet2_ckpt_cm3"], rel=2e-3)
    estimator = runtime.load("pointnet2", threads=1)
    assert estimator.metadata["checkpoint_sha256"] == file_sha256(shipped("pointnet2", "ckpt"))


def test_the_ensemble_works_with_no_files_given(card, check_crops):
    from greenhouse_vision.api import load

    crops, truth = check_crops
    model = load("ensemble")  # the shipped calibration and the shipped regressor as its member
    got = _volumes(model.predict(crops))
    _close(got, card["check"]["ensemble_cm3"], rel=1e-4)
    error = np.mean([min(abs(v - t) / t, 1.0) if v is not None else 1.0 for v, t in zip(got, truth)])
    assert math.isfinite(error) and error < 0.5
    calibration = json.loads(shipped("pointnet2", "calibration").read_text())
    assert calibration["member_identities"]["pointnet2"] == file_sha256(shipped("pointnet2", "ckpt"))


def test_a_path_still_wins_and_an_unknown_member_is_still_asked_for(tmp_path, check_crops):
    import warnings

    from greenhouse_vision.api import load

    calibration = json.loads(shipped("pointnet2", "calibration").read_text())
    calibration["member_identities"]["pointnet2"] = "0" * 64  # calibrated with some other regressor
    other = tmp_path / "cal.json"
    other.write_text(json.dumps(calibration))
    with pytest.raises(ValueError, match="pass members="):
        load("ensemble", calibration=other)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load("ensemble", calibration=other, members={"pointnet2": str(shipped("pointnet2", "onnx"))})
    assert any("another model" in str(w.message) for w in caught)


def test_a_crop_beyond_the_shipped_domain_says_so_and_its_interval_widens(check_crops):
    from greenhouse_vision.api import load

    crops, _ = check_crops
    near = crops[0]
    far = near + np.array([0.0, 0.0, 2.5], dtype=np.float32)  # the same fruit 2.5 m further off (beyond 2.8 m)
    for model in (load("ensemble"), load("pointnet2")):
        (inside,) = model.predict(near)
        (beyond,) = model.predict(far)
        assert inside.outside is None, inside.outside
        assert beyond.outside and "distance" in beyond.outside, beyond.outside
        width = lambda r: (r.upper_cm3 - r.lower_cm3) / r.calibrated_cm3  # noqa: E731
        assert width(beyond) > 1.5 * width(inside)


def test_the_shipped_calibration_updates_to_measured_fruit_by_name(tmp_path, capsys, check_crops):
    """The few-shot path with nothing but names: --methods ransac,pointnet2 and --calibration shipped; the updated
    file then loads as an ensemble whose regressor member is the shipped one, with no path given."""
    from greenhouse_vision import evaluate
    from greenhouse_vision.api import load

    out = tmp_path / "mine.json"
    args = ["--synthetic", "realistic", "--count", "12", "--data-seed", "9", "--no-progress"]
    code = evaluate.main([*args, "--methods", "ransac,pointnet2", "--calibration", "shipped", "--calibrate", str(out)])
    assert code == 0 and "updated ensemble on 12 fruit" in capsys.readouterr().out
    saved = json.loads(out.read_text())
    assert saved["few_shot_of"] == "shipped"
    assert saved["member_identities"]["pointnet2"] == file_sha256(shipped("pointnet2", "ckpt"))
    crops, _ = check_crops
    (result,) = load("ensemble", calibration=out).predict(crops[0])
    assert result.found and result.lower_cm3 < result.calibrated_cm3 < result.upper_cm3
    from greenhouse_vision.trainers.evaluation import build_methods

    with pytest.raises(ValueError, match=r"\['pointnet2'\] \(shipped\) or LABEL=CHECKPOINT"):
        build_methods("pointnet3")

"""Error bars through the Python API: ``load(..., calibration=)`` and ``load("ensemble")`` give what gv-evaluate
gives for the same crops."""

import math

import numpy as np
import pytest

from greenhouse_vision import load
from greenhouse_vision.calibration_files import FITTER_DEFAULTS, fitter_settings_notes, save_calibrations
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.trainers.calibration import ENSEMBLE, apply_calibrations, calibrate, ensemble_rows
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops

# the fixture's file stores no fitter settings (as files before they were stored): load() says so, each time;
# the test of that warning reads it, the others need not
pytestmark = pytest.mark.filterwarnings("ignore:.*'ransac' calibration:UserWarning")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A calibration of ransac and direct (fitters: no weights needed) on 60 crops, and 12 other crops."""
    methods = build_methods("ransac,direct", iterations=200)
    spec = named_set("noisy_segment")
    calibration_crops = [generate_crop(spec, 1, i) for i in range(60)]
    calibrations = calibrate(evaluate_crops(calibration_crops, methods, progress=False))
    path = save_calibrations(calibrations, tmp_path_factory.mktemp("cal") / "cal.json")
    crops = [generate_crop(spec, 2, i) for i in range(12)]
    rows = evaluate_crops(crops, methods, progress=False)
    apply_calibrations(rows, calibrations)
    rows += ensemble_rows(rows, calibrations)
    return path, crops, rows


def test_a_calibrated_fitter_gives_gv_evaluates_intervals(setup):
    path, crops, rows = setup
    results = load("ransac", calibration=path, num_hypotheses=200).predict([c.points for c in crops])
    expected = [r for r in rows if r["method"] == "ransac"]
    for result, row in zip(results, expected):
        assert result.found == row["found"]
        if not result.found:
            assert result.lower_cm3 is None and result.flagged is None
            continue
        # the API reads points as float32: the geometric refinement's inliers at τ may then differ by a point
        # from gv-evaluate's float64 fit, and the σ model (quadratic in the fit's features) doubles that at most
        assert result.volume_cm3 == pytest.approx(row["volume_cm3"], rel=1e-3)
        for key in ("calibrated_cm3", "volume_std_cm3", "lower_cm3", "upper_cm3"):
            assert getattr(result, key) == pytest.approx(row[key], rel=2e-3), key  # (its features from float32 points)
        assert result.lower_cm3 < result.calibrated_cm3 < result.upper_cm3
        assert result.flagged == row["flagged"]
        assert {"lower_cm3", "upper_cm3", "flagged"} <= set(result.to_dict())


def test_the_ensemble_through_load_matches_gv_evaluate(setup):
    path, crops, rows = setup
    results = load(ENSEMBLE, calibration=path, num_hypotheses=200).predict([c.points for c in crops])
    expected = [r for r in rows if r["method"] == ENSEMBLE]
    assert len(results) == len(expected) == 12
    for result, row in zip(results, expected):
        assert result.found == row["found"]
        assert result.volume_cm3 == pytest.approx(row["volume_cm3"], rel=1e-3)
        assert result.lower_cm3 == pytest.approx(row["lower_cm3"], rel=1e-3)
        assert result.upper_cm3 == pytest.approx(row["upper_cm3"], rel=1e-3)
        assert math.isclose(result.calibrated_cm3, result.volume_cm3)  # the ensemble reports its calibrated centre


def test_uncalibrated_models_give_no_error_bar_and_bad_calibrations_are_refused(setup, tmp_path, monkeypatch):
    path, crops, _ = setup
    (result,) = load("ransac", num_hypotheses=200).predict(crops[0].points)
    assert result.volume_std_cm3 is None and result.lower_cm3 is None
    import greenhouse_vision.resources as resources

    monkeypatch.setattr(resources, "weights_dir", lambda: tmp_path / "no-weights")  # an install without them
    with pytest.raises(ValueError, match=r"calibration=FILE.*make weights"):
        load(ENSEMBLE)
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"has no calibration 'pointnet2'; it has \['direct', 'ensemble', 'ransac'\]"):
        load("ransac", calibration=path, method="pointnet2")
    with pytest.raises(ValueError, match=r"name one \(method\)"):
        load("llsq", calibration=path)  # a fitter the file does not know, and no single regressor entry
    with pytest.raises(FileNotFoundError, match="no calibration file"):
        load("ransac", calibration=tmp_path / "absent.json")
    assert np.isfinite(load("direct", calibration=path).predict(crops[0].points)[0].upper_cm3)


def test_predict_cli_writes_intervals_for_the_ensemble(setup, tmp_path, capsys):
    import csv

    from greenhouse_vision import predict as predict_cli
    from greenhouse_vision.datasets import save_crop

    path, crops, rows = setup
    folder = tmp_path / "crops"
    folder.mkdir()
    for i, crop in enumerate(crops[:4]):
        save_crop(folder / f"c{i}.npz", crop)
    out = tmp_path / "out"
    args = ["--model", ENSEMBLE, "--calibration", str(path), str(folder), "--out", str(out), "--no-progress"]
    assert predict_cli.main(args) == 0
    assert "90 % interval cm³" in capsys.readouterr().out
    written = list(csv.DictReader((out / "predictions.csv").open()))
    expected = load(ENSEMBLE, calibration=path).predict([c.points for c in crops[:4]])  # ransac at its defaults
    for row, want in zip(written, expected):
        assert float(row["lower_cm3"]) == pytest.approx(want.lower_cm3, rel=1e-4)
        assert float(row["upper_cm3"]) == pytest.approx(want.upper_cm3, rel=1e-4)
    assert predict_cli.main([*args[:4], "--member", "pointnet2", str(folder), "--out", str(out)]) == 2
    assert "expected LABEL=PATH" in capsys.readouterr().err


def test_the_api_fitter_is_the_hard_fitter_whatever_the_order_of_the_crops(setup):
    """``load("ransac")`` runs `models.fitter.RansacFitter` (the one implementation, torch or not), each crop from
    its own seed: the same volumes as the fitter itself, in any order; a setting it does not have is refused."""
    from greenhouse_vision.models.fitter import RansacFitter

    path, crops, _ = setup
    points = [c.points.astype(np.float32) for c in crops]  # (what the API reads a crop as)
    results = load("ransac", calibration=path, num_hypotheses=200).predict(points)
    fits = RansacFitter(num_hypotheses=200).fit_many(points)
    assert sum(r.found for r in results) >= 8
    for result, fit in zip(results, fits):
        assert result.found == fit.found and (not fit.found or result.volume_cm3 == pytest.approx(fit.volume * 1e6))
    backwards = load("ransac", calibration=path, num_hypotheses=200).predict(points[::-1])[::-1]
    assert [r.volume_cm3 for r in backwards] == pytest.approx([r.volume_cm3 for r in results], nan_ok=True)
    with pytest.raises(ValueError, match=r"unknown fitter settings \['backend'\]"):
        load("ransac", backend="numpy")


def test_a_fitter_from_a_calibration_file_fits_as_it_was_calibrated(setup, tmp_path):
    """gv-evaluate stores the fitter's settings beside the calibration; load() takes them (unless told otherwise),
    so the intervals belong to the fitter they were measured for."""
    import json

    path, crops, _ = setup
    data = json.loads(path.read_text())
    data["fitter_settings"] = {"ransac": {"restarts": 3, "num_hypotheses": 200, "fruit": "tomato"}}
    stored = tmp_path / "with_settings.json"
    stored.write_text(json.dumps(data))
    alone = load("ransac", calibration=stored)
    assert (alone.fitter.restarts, alone.fitter.num_hypotheses, alone.fitter.fruit) == (3, 200, "tomato")
    assert load("ransac", calibration=stored, restarts=1).fitter.restarts == 1  # an argument wins
    member = load(ENSEMBLE, calibration=stored).members["ransac"]
    assert (member.fitter.restarts, member.fitter.num_hypotheses) == (3, 200)
    assert load(ENSEMBLE, calibration=path).members["ransac"].fitter.restarts == 1  # an older file: defaults
    assert load("direct", calibration=stored).calibration.method == "direct"  # other fitters are untouched


def test_a_calibration_that_may_describe_another_fitter_is_said_to(setup, tmp_path):
    """A file written before the fitter's settings were stored, or before one of them existed, or a fit told to
    differ from the calibrated one: load() warns, naming the setting and the value the fitter runs with."""
    import json
    import warnings

    path, crops, _ = setup
    with pytest.warns(UserWarning, match="does not record the fitter settings"):  # the fixture's file: none stored
        load("ransac", calibration=path)
    data = json.loads(path.read_text())
    older = {key: value for key, value in FITTER_DEFAULTS.items() if key != "rescale_window"}
    data["fitter_settings"] = {"ransac": {**older, "num_hypotheses": 200}}
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps(data))
    with pytest.warns(UserWarning, match=r"records no rescale_window .* runs with rescale_window=3\.0"):
        load(ENSEMBLE, calibration=partial)
    data["fitter_settings"]["ransac"]["rescale_window"] = 3.0
    full = tmp_path / "full.json"
    full.write_text(json.dumps(data))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every setting recorded and used as stored: silent
        assert load("ransac", calibration=full).fitter.num_hypotheses == 200
        load(ENSEMBLE, calibration=full)
    with pytest.warns(UserWarning, match="made with num_hypotheses=200; this fit uses num_hypotheses=100"):
        load("ransac", calibration=full, num_hypotheses=100)


def test_fitter_settings_notes_only_speak_of_calibrated_fitters():
    # a file from before grazing existed describes the fitter that grazing=1 reproduces: silent at 1, not at 0
    before = {key: value for key, value in FITTER_DEFAULTS.items() if key not in ("grazing", "lateral_noise")}
    older = {"fitter_settings": {"ransac": before}}
    assert fitter_settings_notes("f.json", {"ransac": None}, older) == []
    (note,) = fitter_settings_notes("f.json", {"ransac": None}, older, {**FITTER_DEFAULTS, "grazing": 0.0})
    assert "records no grazing, lateral_noise" in note and "grazing=0.0, lateral_noise=0.5" in note
    # before rescale_window existed the fitter read its noise within τ only: a fit at 1 is that fitter, at 3 not
    windowless = {"fitter_settings": {"ransac": {k: v for k, v in FITTER_DEFAULTS.items() if k != "rescale_window"}}}
    at_one = {**FITTER_DEFAULTS, "rescale_window": 1.0}
    assert fitter_settings_notes("f.json", {"ransac": None}, windowless, at_one) == []
    assert "records no rescale_window" in fitter_settings_notes("f.json", {"ransac": None}, windowless)[0]
    # before them: no crop-extent bound (today's 1.3 is another fitter) and one restart (today's default too)
    unbounded = {k: v for k, v in FITTER_DEFAULTS.items() if k not in ("max_crop_extent", "restarts")}
    (note,) = fitter_settings_notes("f.json", {"ransac": None}, {"fitter_settings": {"ransac": unbounded}})
    assert "records no max_crop_extent (" in note and "max_crop_extent=1.3" in note and "restarts" not in note
    # before the geometric refinement the fitter ended with the local optimisation: silent without it, not with it
    unrefined = {"fitter_settings": {"ransac": {k: v for k, v in FITTER_DEFAULTS.items() if k != "geometric"}}}
    assert fitter_settings_notes("f.json", {"ransac": None}, unrefined, {**FITTER_DEFAULTS, "geometric": False}) == []
    assert "records no geometric" in fitter_settings_notes("f.json", {"ransac": None}, unrefined)[0]
    # before the round-fruit prior the fit kept its own depth: silent without the prior (its noise factor then
    # does nothing), not with it
    unround = {k: v for k, v in FITTER_DEFAULTS.items() if k not in ("roundness", "roundness_noise")}
    unround = {"fitter_settings": {"ransac": unround}}
    assert fitter_settings_notes("f.json", {"ransac": None}, unround, {**FITTER_DEFAULTS, "roundness": None}) == []
    (note,) = fitter_settings_notes("f.json", {"ransac": None}, unround)
    assert "records no roundness, roundness_noise" in note and "roundness=0.1, roundness_noise=3.0" in note
    stored = {"fitter_settings": {"ransac": dict(FITTER_DEFAULTS)}}
    assert fitter_settings_notes("f.json", {"direct": None}, {}) == []  # no hard-fitter calibration: nothing
    assert fitter_settings_notes("f.json", {"ransac": None}, stored) == []
    assert fitter_settings_notes("f.json", {"ransac": None}, stored, {**FITTER_DEFAULTS, "restarts": 3}) == [
        "f.json: its 'ransac' calibration was made with restarts=1; this fit uses restarts=3: its intervals "
        "describe the other fitter"
    ]


def test_a_batch_where_the_fitter_finds_nothing_gives_results_not_an_error(setup):
    """No crop of the batch gets a fit, so none has the fit's features: the fitter's and the ensemble's results
    say why, with no interval, instead of 'calibration of ransac needs features'."""
    path, crops, _ = setup
    rng = np.random.default_rng(0)
    flat = [np.column_stack([rng.uniform(-0.03, 0.03, (12, 2)), np.full(12, 0.7)]) for _ in range(2)]  # a plane
    results = load("ransac", calibration=path, num_hypotheses=200).predict(flat)
    assert [r.found for r in results] == [False, False] and all(r.reason for r in results)
    assert all(r.calibrated_cm3 is None and r.lower_cm3 is None for r in results)
    ensemble = load(ENSEMBLE, calibration=path).predict(flat)  # its other member (direct) still answers
    assert len(ensemble) == 2 and all(r.found == (r.lower_cm3 is not None) for r in ensemble)


def test_a_calibration_made_with_another_model_is_warned_about(tmp_path, recwarn):
    import hashlib
    import warnings

    from greenhouse_vision.api import _check_identity, model_identity
    from greenhouse_vision.evaluate import _identities

    model, other = tmp_path / "a.ckpt", tmp_path / "b.ckpt"
    model.write_bytes(b"weights of a")
    other.write_bytes(b"weights of b")
    assert model_identity(model) == hashlib.sha256(b"weights of a").hexdigest()
    assert model_identity("ransac") is None
    assert _identities(f"ransac,pointnet2={model}") == {"pointnet2": model_identity(model)}
    extra = {"member_identities": {"pointnet2": model_identity(model)}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same model, or nothing recorded: no word
        _check_identity("cal.json", extra, "pointnet2", model)
        _check_identity("cal.json", {}, "pointnet2", other)
    with pytest.warns(UserWarning, match=r"cal.json: its 'pointnet2' calibration was made with another model"):
        _check_identity("cal.json", extra, "pointnet2", other)

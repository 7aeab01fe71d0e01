"""Few-shot calibration (trainers.few_shot): a base calibration moved to a shifted domain with 20 fruit, tested on
200 others of that domain. Rows are drawn with known errors: each fruit's views share a per-fruit error (a fruit
seen several times is not several fruit), and the shifted domain moves each method's bias and widens its errors
as a camera or fruit change would."""

import logging
import math

import numpy as np
import pytest

from greenhouse_vision.calibration_files import load_calibrations, save_calibrations
from greenhouse_vision.trainers.calibration import (
    ENSEMBLE,
    apply_calibrations,
    calibrate,
    ensemble_rows,
    uncertainty_summary,
)
from greenhouse_vision.trainers.few_shot import PRIOR_BIAS, _clearly_better, few_shot, fruit_keys, shift
from greenhouse_vision.uncertainty import _quantile_z

BASE = {"near": (-0.1, 0.08), "far": (0.0, 0.15)}  # method → (log bias, log σ) in the calibration's domain


def _rows(fruit: int, views: int, seed: int, domain=BASE, shared: float = 0.6, start: int = 0) -> list[dict]:
    """``fruit`` × ``views`` crops; per method a log error bias + σ·(√shared·fruit's draw + √(1−shared)·view's)."""
    rng = np.random.default_rng(seed)
    rows = []
    for f in range(fruit):
        true = rng.uniform(50, 400)
        own = {m: rng.normal() for m in domain}
        for v in range(views):
            index = (start + f) * views + v
            distance, points = rng.uniform(0.3, 1.3), int(rng.integers(200, 2000))
            for method, (bias, sigma) in domain.items():
                draw = math.sqrt(shared) * own[method] + math.sqrt(1 - shared) * rng.normal()
                volume = true * math.exp(bias + sigma * draw)
                rows.append(
                    {
                        "index": index,
                        "file": None,
                        "fruit": "apple",
                        "object_id": f"F{start + f}",
                        "frame_id": str(v),
                        "method": method,
                        "distance_m": distance,
                        "num_points": points,
                        "found": True,
                        "volume_cm3": volume,
                        "true_volume_cm3": true,
                        "rve": abs(volume - true) / true,
                        "iou": math.nan,
                        "num_inliers": 0,
                        "inlier_precision": math.nan,
                        "inlier_recall": math.nan,
                        "seconds": 0.001,
                        "reason": None,
                        "u_log_distance": math.log(distance),
                        "u_log_points": math.log(points),
                    }
                )
    return rows


@pytest.fixture(scope="module")
def base():
    return calibrate(_rows(1500, 1, seed=0))


def _scores(calibrations, rows):
    rows = [dict(r) for r in rows]
    apply_calibrations(rows, calibrations)
    rows += ensemble_rows(rows, calibrations)
    summary = uncertainty_summary(rows)
    return {m: (summary[m]["mrve_calibrated"], summary[m]["coverage"]) for m in ("near", "far", ENSEMBLE)}


SHIFT = {"near": (0.25, 0.12), "far": (-0.3, 0.2)}  # a camera that over-reads one method and under-reads the other


def test_a_shifted_domain_loses_its_bias_and_gets_its_coverage_back(base):
    test = _rows(200, 3, seed=99, domain=SHIFT, start=10_000)
    before = _scores(base, test)
    coverages, errors = [], []
    for seed in range(5):  # five draws of the 20 measured fruit
        updated = few_shot(base, _rows(20, 3, seed=10 + seed, domain=SHIFT))
        after = _scores(updated, test)
        coverages.append([after[m][1] for m in after])
        errors.append([after[m][0] for m in after])
        for method in ("near", "far"):
            assert updated[method].report["few_shot"]["fruit"] == 20
            assert after[method][0] < before[method][0], (method, seed)
        # the ensemble is never worse than its best member on the other fruit
        assert after[ENSEMBLE][0] <= 1.02 * min(after["near"][0], after["far"][0]), seed
    for k, method in enumerate(("near", "far", ENSEMBLE)):
        assert np.mean(errors, 0)[k] < 0.7 * before[method][0], method
    mean = np.mean(coverages, 0)
    assert before["near"][1] < 0.6 and before["far"][1] < 0.8  # the base's intervals miss the shifted truths
    assert ((mean >= 0.85) & (mean <= 0.96)).all(), mean
    assert np.min(coverages) >= 0.78, coverages


def test_the_same_domain_is_left_about_as_it_was(base):
    """Twenty fruit of the calibration's own domain: biases near 0, widths near 1, coverage still 0.9."""
    updated = few_shot(base, _rows(20, 3, seed=3))
    for method in ("near", "far"):
        shot = updated[method].report["few_shot"]
        assert abs(shot["bias"]) < 0.06 and 0.7 < shot["width"] < 1.5, (method, shot)
    after = _scores(updated, _rows(200, 3, seed=98, start=10_000))
    assert all(0.84 <= coverage <= 0.97 for _, coverage in after.values()), after


def test_the_bias_is_shrunk_towards_zero_as_a_normal_prior_says():
    """Known answer: n fruit, each one crop with residual 0.2 and a base interval of half-width h."""
    z, h = _quantile_z(0.9), 0.3
    for n in (1, 4, 40):
        center = np.full(n, 0.2)
        update = shift(center, center - h, center + h, np.zeros(n), [f"f{i}" for i in range(n)], 0.9)
        variance = (h / z) ** 2 / n  # one pseudo-fruit of the base's spread, no spread between the fruit
        expected = 0.2 * PRIOR_BIAS**2 / (PRIOR_BIAS**2 + variance / n)
        assert update["bias"] == pytest.approx(expected, rel=1e-9)
        assert update["raw_bias"] == pytest.approx(0.2)
    assert shift(center, center - h, center + h, np.zeros(40), [f"f{i}" for i in range(40)], 0.9)["bias"] > 0.19


def test_views_of_one_fruit_count_as_one_fruit():
    """One fruit seen 30 times is one sample of the bias, not 30: its bias is shrunk as one fruit's."""
    z, h = _quantile_z(0.9), 0.3
    center = np.full(30, 0.2)
    one = shift(center, center - h, center + h, np.zeros(30), ["same"] * 30, 0.9)
    many = shift(center, center - h, center + h, np.zeros(30), [f"f{i}" for i in range(30)], 0.9)
    assert one["fruit"] == 1 and many["fruit"] == 30
    assert one["bias"] == pytest.approx(0.2 * PRIOR_BIAS**2 / (PRIOR_BIAS**2 + (h / z) ** 2))
    assert one["bias"] < many["bias"]


def test_wider_errors_widen_the_intervals_and_a_narrowing_is_held_back():
    rng = np.random.default_rng(0)
    fruit = [f"f{i}" for i in range(20)]
    z, sigma = _quantile_z(0.9), 0.1
    for factor in (2.0, 0.5):
        errors = sigma * factor * rng.normal(size=20)
        center = errors
        update = shift(center, center - z * sigma, center + z * sigma, np.zeros(20), fruit, 0.9)
        if factor > 1:
            assert 1.5 < update["width"] < 3.5
        else:
            assert update["raw_width"] < update["width"] < 1.0  # shrunk towards the base's width


def test_a_member_that_fails_on_the_new_camera_loses_its_weight(base, caplog):
    """far errs ×2.5 either way on this camera: its interval grows to its errors, its weight goes with it, and the
    ensemble stays as good as near alone on the other fruit. A single member takes the ensemble over only when the
    held-out fruit say so clearly (`_clearly_better`)."""
    broken = {"near": (0.0, 0.08), "far": (0.0, 0.9)}
    test = _rows(200, 3, seed=97, domain=broken, shared=0.9, start=10_000)
    for seed in range(4):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            updated = few_shot(base, _rows(20, 3, seed=20 + seed, domain=broken, shared=0.9))
        report = updated[ENSEMBLE].report
        assert report["few_shot"]["base_members"] == ["near", "far"]
        assert ("clearly beats the ensemble" in caplog.text) == (report["members"] != ["near", "far"])
        after = _scores(updated, test)
        assert after[ENSEMBLE][0] <= 1.02 * after["near"][0], seed
        assert updated["far"].report["few_shot"]["width"] > 3  # its interval grows to its errors


def test_the_update_takes_the_measured_crops_into_its_domain():
    """A base calibrated at 0.3–1.3 m, updated on fruit at 1.5–1.9 m: the update's domain holds them (so they are
    not widened twice), the base's stays as it was."""
    near = _rows(400, 1, seed=0)
    for row in near:
        row["d_distance_m"] = row["distance_m"]
    base = calibrate(near)
    measured = _rows(20, 3, seed=7, domain=SHIFT)
    for row in measured:
        row["d_distance_m"] = row["distance_m"] = 1.5 + 0.4 * (row["index"] % 7) / 6
    updated = few_shot(base, measured)
    for name in ("near", "far", ENSEMBLE):
        low, high = updated[name].domain["distance_m"]
        assert low == base[name].domain["distance_m"][0] and high == pytest.approx(1.9)
        assert base[name].domain["distance_m"][1] < 1.31


def test_only_a_clear_held_out_win_hands_the_ensemble_to_one_member():
    rng = np.random.default_rng(0)
    ensemble = rng.uniform(0.1, 0.2, 20)
    assert not _clearly_better(ensemble - 0.002 + rng.normal(0, 0.02, 20), ensemble)  # a tie by chance
    assert _clearly_better(ensemble - 0.05 + rng.normal(0, 0.01, 20), ensemble)  # better on nearly every fruit
    assert not _clearly_better(np.array([0.0]), np.array([1.0]))  # one fruit says nothing


def test_a_few_shot_file_round_trips_and_predicts_the_same(base, tmp_path):
    updated = few_shot(base, _rows(15, 2, seed=5, domain=SHIFT))
    save_calibrations(updated, tmp_path / "few.json", {"data": "test"})
    loaded, extra = load_calibrations(tmp_path / "few.json")
    rows = _rows(30, 2, seed=6, domain=SHIFT, start=500)
    assert _scores(loaded, rows) == _scores(updated, rows)
    assert extra["data"] == "test" and loaded["near"].report["few_shot"]["crops"] == 30


def test_what_cannot_be_updated_is_said():
    with pytest.raises(ValueError, match="has a base calibration"):
        few_shot({}, _rows(3, 1, seed=0))
    base = calibrate(_rows(200, 1, seed=0))
    rows = [r for r in _rows(5, 1, seed=1) if r["method"] == "near"]
    with pytest.raises(ValueError, match="must all be evaluated"):
        few_shot(base, rows)
    assert fruit_keys([{"object_id": None, "file": "a.npz", "index": 3}, {"index": 4}]) == ["a.npz", "#4"]

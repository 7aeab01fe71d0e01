"""Calibration on evaluation rows and the ensemble (trainers.calibration), on rows whose errors are known: two
methods that fail in opposite places, as the fitter (far) and the regressor (near) do."""

import math

import numpy as np
import pytest

from greenhouse_vision.trainers.calibration import (
    ENSEMBLE,
    _widest_share,
    apply_calibrations,
    calibrate,
    distance_table,
    ensemble_rows,
    reliability_figure,
    uncertainty_summary,
)
from greenhouse_vision.trainers.evaluation import summarize


def _rows(count: int, seed: int, fail_every: int = 0, twin: bool = False) -> list[dict]:
    """Method "near" has a log-error σ of 0.03 at 0.3 m growing to 0.5 at 1.3 m and a −10 % bias; "far" has a
    flat σ of 0.15. Every ``fail_every``-th crop "near" finds nothing. ``twin``: a third method "twin", as good as
    "near" whose error is mostly near's own (correlation 0.9: a second regressor trained alike)."""
    rng = np.random.default_rng(seed)
    rows = []
    for index in range(count):
        distance = rng.uniform(0.3, 1.3)
        true = rng.uniform(50, 400)
        points = int(rng.integers(200, 2000))
        sigmas = {"near": 0.03 * math.exp(2.8 * (distance - 0.3)), "far": 0.15}
        bias = {"near": -0.1, "far": 0.0}
        errors = {"near": rng.normal(), "far": rng.normal()}
        if twin:
            sigmas["twin"], bias["twin"] = sigmas["near"], -0.1
            errors["twin"] = 0.9 * errors["near"] + math.sqrt(1 - 0.9**2) * rng.normal()
        for method, sigma in sigmas.items():
            failed = method == "near" and fail_every and index % fail_every == 0
            volume = math.nan if failed else true * math.exp(bias[method] + sigma * errors[method])
            row = {
                "index": index,
                "file": None,
                "fruit": "tomato",
                "object_id": f"T{index}",
                "frame_id": None,
                "method": method,
                "distance_m": distance,
                "num_points": points,
                "found": not failed,
                "volume_cm3": volume,
                "true_volume_cm3": true,
                "rve": 1.0 if failed else abs(volume - true) / true,
                "iou": math.nan,
                "num_inliers": 0,
                "inlier_precision": math.nan,
                "inlier_recall": math.nan,
                "seconds": 0.001,
                "reason": "no fit" if failed else None,
            }
            if not failed:
                row.update({"u_log_distance": math.log(distance), "u_log_points": math.log(points)})
            rows.append(row)
    return rows


@pytest.fixture(scope="module")
def calibrations():
    return calibrate(_rows(4000, seed=0, fail_every=10))


def test_each_method_and_the_ensemble_cover_ninety_percent(calibrations):
    assert set(calibrations) == {"near", "far", ENSEMBLE}
    assert calibrations[ENSEMBLE].report["members"] == ["near", "far"]
    rows = _rows(2000, seed=1, fail_every=10)
    apply_calibrations(rows, calibrations)
    rows += ensemble_rows(rows, calibrations)
    intervals = uncertainty_summary(rows)
    for method in ("near", "far", ENSEMBLE):
        assert intervals[method]["coverage"] == pytest.approx(0.9, abs=0.025), method
        for low, high in ((0.3, 0.6), (0.6, 1.0), (1.0, 1.3)):
            inside = [r for r in rows if r["method"] == method and low <= r["distance_m"] < high]
            covered = [r["covered"] for r in inside if r["covered"] is not None]
            assert np.mean(covered) == pytest.approx(0.9, abs=0.05), (method, low)  # ~700 crops a bin
    near = [r for r in rows if r["method"] == "near" and r["found"]]
    # near's bias (−10 %) is learned: its calibrated volumes are unbiased
    ratio = np.median([r["calibrated_cm3"] / r["true_volume_cm3"] for r in near])
    assert ratio == pytest.approx(1.0, abs=0.01)
    assert np.median([r["volume_cm3"] / r["true_volume_cm3"] for r in near]) == pytest.approx(0.905, abs=0.01)


def test_the_ensemble_beats_both_members_and_answers_when_one_fails(calibrations):
    rows = _rows(2000, seed=2, fail_every=10)
    apply_calibrations(rows, calibrations)
    ensemble = ensemble_rows(rows, calibrations)
    assert len(ensemble) == 2000 and all(r["found"] for r in ensemble)  # "far" answers where "near" failed
    assert all(r["seconds"] == pytest.approx(0.002) for r in ensemble)  # both members' time
    summary = summarize(rows + ensemble)
    best = min(summary["near"]["mrve"], summary["far"]["mrve"])
    assert summary[ENSEMBLE]["mrve"] < 0.8 * best
    # where "near" failed, the ensemble is "far" bias-corrected (its weight is all there is)
    failed = {r["index"] for r in rows if r["method"] == "near" and not r["found"]}
    far = {r["index"]: r for r in rows if r["method"] == "far"}
    for row in ensemble:
        if row["index"] in failed:
            assert row["u_members"] == 1.0
            assert row["volume_cm3"] == pytest.approx(far[row["index"]]["calibrated_cm3"], rel=0.3)


def test_flags_and_the_error_share_of_the_widest_intervals(calibrations):
    rows = _rows(1000, seed=3)
    apply_calibrations(rows, calibrations, flag_width=0.5)
    intervals = uncertainty_summary(rows)
    near = [r for r in rows if r["method"] == "near"]
    flagged = [r for r in near if r["flagged"]]
    assert flagged and all(r["upper_cm3"] - r["lower_cm3"] > 0.5 * r["volume_cm3"] for r in flagged)
    assert all(not r["flagged"] for r in near if r["distance_m"] < 0.5)  # σ < 0.05 there: never half as wide
    assert intervals["near"]["flagged_rate"] == pytest.approx(len(flagged) / len(near))
    # the widest 10 % in cm³ by hand: 20 crops with widths 1 … 20 cm³ and calibrated errors 1 cm³, but 5 cm³ for
    # the two widest: they hold 10 of the 28 cm³ of error (the raw volumes, all 10 cm³ off, are not what a yield
    # report sums)
    hand = []
    for i in range(20):
        error = 5.0 if i >= 18 else 1.0
        hand.append(
            {"method": "m", "found": True, "covered": True, "lower_cm3": 100.0, "upper_cm3": 101.0 + i}
            | {"volume_cm3": 90.0, "true_volume_cm3": 100.0, "calibrated_cm3": 100.0 + error, "flagged": False}
        )
    assert _widest_share(hand) == pytest.approx(10 / 28)
    assert _widest_share(hand, oracle=True) == pytest.approx(10 / 28)  # the widest are the worst here
    hand[0]["calibrated_cm3"] = 120.0  # the narrowest interval now holds the largest error: only the oracle finds it
    assert _widest_share(hand) == pytest.approx(10 / 47)
    assert _widest_share(hand, oracle=True) == pytest.approx(25 / 47)
    assert intervals["near"]["top10_error_share"] >= intervals["near"]["widest10_error_share"]


def test_reports(calibrations):
    rows = _rows(300, seed=4)
    apply_calibrations(rows, calibrations)
    rows += ensemble_rows(rows, calibrations)
    table = distance_table(rows)
    assert "| near |" in table and "| ensemble |" in table and "0.6–0.9 m" in table
    figure = reliability_figure(rows)
    lines = figure.axes[0].get_lines()
    assert {line.get_label() for line in lines} == {"calibrated", "near", "far", ENSEMBLE}
    near = next(line for line in lines if line.get_label() == "near")
    assert np.allclose(near.get_xdata(), [0.5, 0.6, 0.7, 0.8, 0.9, 0.95])
    assert np.all(np.diff(near.get_ydata()) >= 0)  # wider nominal intervals cover at least as much


def test_ensemble_needs_its_calibration_and_members(calibrations):
    rows = _rows(50, seed=5)
    alone = {k: v for k, v in calibrations.items() if k != ENSEMBLE}
    with pytest.raises(ValueError, match="has no ensemble"):
        ensemble_rows(rows, alone)
    with pytest.raises(ValueError, match=r"needs its members \['near', 'far'\]; \['far'\] not evaluated"):
        ensemble_rows([r for r in rows if r["method"] == "near"], calibrations)
    only_one = calibrate([r for r in _rows(200, seed=6) if r["method"] == "far"])
    assert set(only_one) == {"far"}  # one method: nothing to combine


def _view(frame: str, obj: str, center: float, sigma: float, flagged: bool = False, true: float = 120.0) -> dict:
    return {
        "method": "m",
        "object_id": obj,
        "frame_id": frame,
        "file": None,
        "distance_m": 0.8,
        "found": True,
        "volume_cm3": center,
        "calibrated_cm3": center,
        "volume_std_cm3": center * math.sqrt(math.expm1(sigma**2)),
        "lower_cm3": center * math.exp(-1.645 * sigma),
        "upper_cm3": center * math.exp(1.645 * sigma),
        "flagged": flagged,
        "true_volume_cm3": true,
    }


def test_yield_report_fuses_views_by_inverse_variance_and_leaves_flagged_crops_out():
    from greenhouse_vision.trainers.yield_report import yield_markdown, yield_report

    rows = [
        _view("0", "T1", 100.0, 0.1),
        _view("1", "T1", 200.0, 0.2),  # a quarter of the first view's weight
        _view("0", "T2", 50.0, 0.9, flagged=True, true=60.0),
        _view("1", "T2", 80.0, 0.8, flagged=True, true=60.0),
    ]
    report = yield_report(rows)["m"]
    t1, t2 = report["objects"]["T1"], report["objects"]["T2"]
    assert t1["fused_cm3"] == pytest.approx(100 * 2**0.2)  # exp(0.8·ln 100 + 0.2·ln 200)
    # the views' errors taken as fully correlated: the fused log half-width is the weighted mean of theirs
    assert math.log(t1["fused_upper_cm3"] / t1["fused_cm3"]) == pytest.approx(1.645 * (0.8 * 0.1 + 0.2 * 0.2))
    assert t1["median_cm3"] == pytest.approx(150.0) and not t1["flagged"]
    assert t2["flagged"]  # every view too uncertain: the object is flagged and left out of the fused total
    total = report["total"]
    assert total["objects_flagged"] == 1 and total["fused_true_cm3"] == pytest.approx(120.0)
    assert total["fused_lower_cm3"] < t1["fused_cm3"] < total["fused_upper_cm3"]
    frame = report["frames"]["0"]
    assert frame["flagged"] == 1 and frame["total_cm3"] == pytest.approx(150.0)  # the raw total keeps everything
    # the frame's calibrated total is T1's view alone: its lognormal mean 100·e^(σ²/2)
    assert frame["calibrated_total_cm3"] == pytest.approx(100 * math.exp(0.005))
    assert "1 objects flagged" in yield_markdown({"m": report})


def test_ignored_features_are_left_out_as_if_the_rows_never_had_them():
    rows = _rows(600, seed=7, fail_every=10)
    ablated = calibrate(rows, ignore=["log_points"])
    stripped = [{k: v for k, v in r.items() if k != "u_log_points"} for r in rows]
    without = calibrate(stripped)
    assert set(ablated) == set(without) == {"near", "far", ENSEMBLE}
    for name in ablated:
        assert ablated[name].to_dict() == without[name].to_dict()
    assert "log_points" in calibrate(rows)["near"].features and "log_points" not in ablated["near"].features
    with pytest.raises(ValueError, match=r"unknown uncertainty features \['log_pionts'\] to ignore"):
        calibrate(rows, ignore=["log_pionts"])


def test_the_ensemble_counts_two_members_that_err_together_as_less_than_two():
    rows = _rows(4000, seed=5, twin=True)
    correlated, independent = calibrate(rows), calibrate(rows, correlated=False)
    members = correlated[ENSEMBLE].report["members"]
    correlation = np.array(correlated[ENSEMBLE].report["correlation"])
    near, twin, far = (members.index(m) for m in ("near", "twin", "far"))
    assert correlation[near, twin] == pytest.approx(0.9 * 0.9, abs=0.03)  # 0.9, shrunk by a tenth towards I
    assert abs(correlation[near, far]) < 0.05
    assert "correlation" not in independent[ENSEMBLE].report
    test = _rows(3000, seed=6, twin=True)
    mrve = {}
    for name, calibration in (("correlated", correlated), ("independent", independent)):
        scored = [dict(r) for r in test]
        apply_calibrations(scored, calibration)
        mrve[name] = summarize(ensemble_rows(scored, calibration))[ENSEMBLE]["mrve"]
    # as independent, "near" and "twin" outvote "far" where both are poor; weighed by their correlation, not
    assert mrve["correlated"] < 0.985 * mrve["independent"], mrve  # 0.073 against 0.075 here

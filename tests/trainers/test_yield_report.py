"""The yield report on hand-made rows: per-object medians and spreads, per-frame totals, the thesis's total error,
and with calibrated intervals the fused objects, flagged views and the totals' intervals — every figure by hand."""

import json
import math

import numpy as np
import pytest

from greenhouse_vision.trainers.yield_report import write_yield, yield_markdown, yield_report

Z90 = 1.6448536269514722  # the standard normal's 95 % quantile: a two-sided 90 % interval


def _row(obj, frame, volume, true, found=True, method="m", distance=0.8, **extra):
    return {
        "method": method,
        "object_id": obj,
        "frame_id": frame,
        "found": found,
        "volume_cm3": volume if found else float("nan"),
        "true_volume_cm3": true,
        "distance_m": distance,
        "file": f"{obj}_{frame}.npz",
        **extra,
    }


@pytest.fixture
def rows():
    return [
        # T1 (true 120): seen in four frames, one failed fit
        _row("T1", "0", 100.0, 120.0, distance=0.7),
        _row("T1", "1", 110.0, 120.0, distance=0.8),
        _row("T1", "2", 130.0, 120.0, distance=0.9),
        _row("T1", "3", 0.0, 120.0, found=False, distance=1.0),
        # T2 (true 50): two frames
        _row("T2", "0", 40.0, 50.0),
        _row("T2", "1", 60.0, 50.0),
        # T3: no ground truth, one frame
        _row("T3", "1", 75.0, float("nan")),
        # another method on the same crops: never mixed in
        _row("T1", "0", 500.0, 120.0, method="other"),
    ]


def test_objects_frames_and_total_by_hand(rows):
    report = yield_report(rows)
    assert list(report) == ["m", "other"]
    objects, frames, total = report["m"]["objects"], report["m"]["frames"], report["m"]["total"]
    t1 = objects["T1"]
    assert (t1["frames"], t1["found"]) == (4, 3)
    assert t1["median_cm3"] == 110.0 and (t1["min_cm3"], t1["max_cm3"]) == (100.0, 130.0)
    assert t1["iqr_cm3"] == pytest.approx(120.0 - 105.0)  # quartiles of 100, 110, 130 (linear): 105 and 120
    assert t1["relative_error"] == pytest.approx(10 / 120) and t1["true_cm3"] == 120.0
    assert t1["distance_m"] == pytest.approx(0.85)  # the median of 0.7, 0.8, 0.9, 1.0
    assert objects["T2"]["median_cm3"] == 50.0 and objects["T2"]["relative_error"] == 0.0
    assert math.isnan(objects["T3"]["relative_error"]) and objects["T3"]["median_cm3"] == 75.0
    assert frames["0"] == {"crops": 2, "found": 2, "total_cm3": 140.0, "true_total_cm3": 170.0}
    assert frames["1"]["total_cm3"] == 245.0 and math.isnan(frames["1"]["true_total_cm3"])  # T3 has no truth
    assert frames["3"] == {"crops": 1, "found": 0, "total_cm3": 0.0, "true_total_cm3": 120.0}
    assert list(frames) == ["0", "1", "2", "3"]
    # TotRelVolErr over the objects with truth: |(110 + 50) − (120 + 50)| / 170
    assert total["total_rve"] == pytest.approx(10 / 170)
    assert total["estimated_cm3"] == pytest.approx(110.0 + 50.0 + 75.0)  # every object's median
    assert total["true_cm3"] == 170.0 and (total["objects"], total["objects_with_truth"]) == (3, 2)
    assert total["median_object_error"] == pytest.approx((10 / 120) / 2) and total["max_object_error"] == 10 / 120
    assert report["other"]["objects"]["T1"]["median_cm3"] == 500.0


def test_an_object_never_fitted_counts_as_a_full_miss():
    rows = [_row("A", "0", 0.0, 80.0, found=False), _row("B", "0", 90.0, 100.0)]
    total = yield_report(rows)["m"]["total"]
    assert total["max_object_error"] == 1.0 and total["median_object_error"] == pytest.approx((1.0 + 0.1) / 2)
    assert total["total_rve"] == pytest.approx(abs(90.0 - 180.0) / 180.0)  # A's estimate counts as 0
    a = yield_report(rows)["m"]["objects"]["A"]
    assert a["found"] == 0 and math.isnan(a["median_cm3"]) and math.isnan(a["iqr_cm3"]) and math.isnan(a["min_cm3"])


def test_rows_without_an_object_id_are_their_own_objects():
    rows = [_row(None, "0", 10.0, 10.0), _row(None, "1", 20.0, 20.0)]
    assert sorted(yield_report(rows)["m"]["objects"]) == ["None_0.npz", "None_1.npz"]


def _calibrated(obj, frame, calibrated, log_sigma, true, flagged=False, found=True):
    """A row with a lognormal interval: std from the log σ, bounds at ±Z90·σ in log space."""
    std = calibrated * math.sqrt(math.expm1(log_sigma**2))
    lower, upper = calibrated * math.exp(-Z90 * log_sigma), calibrated * math.exp(Z90 * log_sigma)
    extra = {"calibrated_cm3": calibrated, "volume_std_cm3": std, "lower_cm3": lower, "upper_cm3": upper}
    return _row(obj, frame, calibrated, true, found=found, flagged=flagged, **extra)


def test_fused_objects_and_the_totals_intervals_by_hand():
    rows = [
        _calibrated("T1", "0", 100.0, 0.1, 105.0),
        _calibrated("T1", "1", 121.0, 0.2, 105.0),
        _calibrated("T2", "0", 50.0, 0.3, 40.0, flagged=True),
        _calibrated("T2", "1", 60.0, 0.3, 40.0, flagged=True),
        _calibrated("T3", "1", 80.0, 0.15, 90.0, flagged=True),
        _calibrated("T3", "2", 90.0, 0.25, 90.0),
    ]
    report = yield_report(rows)["m"]
    t1 = report["objects"]["T1"]
    # weights ∝ 1/σ²: 100 and 25 → 0.8 and 0.2, in log space
    assert t1["fused_cm3"] == pytest.approx(100.0**0.8 * 121.0**0.2)
    assert t1["fused_lower_cm3"] == pytest.approx(100.0**0.8 * 121.0**0.2 * math.exp(-Z90 * (0.8 * 0.1 + 0.2 * 0.2)))
    assert t1["fused_upper_cm3"] == pytest.approx(100.0**0.8 * 121.0**0.2 * math.exp(Z90 * 0.12))
    assert t1["fused_error"] == pytest.approx(abs(t1["fused_cm3"] - 105.0) / 105.0)
    assert t1["flagged"] is False
    assert report["objects"]["T2"]["flagged"] is True  # every view flagged
    assert report["objects"]["T3"]["flagged"] is False  # one usable view is enough
    assert report["objects"]["T2"]["fused_cm3"] == pytest.approx(math.sqrt(50.0 * 60.0))  # equal σ: geometric mean
    # frame 1: T1 (121, σ 0.2) kept; T2 and T3 flagged and left out, counted
    frame = report["frames"]["1"]
    mean = 121.0 * math.exp(0.02)
    assert frame["calibrated_total_cm3"] == pytest.approx(mean) and frame["flagged"] == 2
    half = Z90 * mean * math.sqrt(math.expm1(0.04))
    assert frame["total_lower_cm3"] == pytest.approx(mean - half) and frame["total_upper_cm3"] == pytest.approx(
        mean + half
    )
    # the total: T1 and T3 fused (unflagged), T2 left out; each object's σ read back from its fused interval
    total = report["total"]
    kept = [report["objects"]["T1"], report["objects"]["T3"]]
    sigmas = [math.log(o["fused_upper_cm3"] / o["fused_lower_cm3"]) / (2 * Z90) for o in kept]
    assert sigmas[0] == pytest.approx(0.12)
    means = [o["fused_cm3"] * math.exp(s**2 / 2) for o, s in zip(kept, sigmas)]
    spread = Z90 * math.sqrt(sum(m**2 * math.expm1(s**2) for m, s in zip(means, sigmas)))
    assert total["fused_cm3"] == pytest.approx(sum(means))
    assert total["fused_lower_cm3"] == pytest.approx(sum(means) - spread)
    assert total["fused_upper_cm3"] == pytest.approx(sum(means) + spread)
    assert total["fused_true_cm3"] == pytest.approx(105.0 + 90.0) and total["objects_flagged"] == 1


def test_interval_edge_cases():
    # a view without a usable interval (zero std, or not found) is not fused; an object with none is flagged
    zero = _calibrated("A", "0", 100.0, 0.0, 100.0)
    lost = _calibrated("B", "0", 80.0, 0.2, 90.0, found=False)
    report = yield_report([zero, lost, _calibrated("C", "0", 10.0, 0.1, float("nan"))])["m"]
    assert report["objects"]["A"]["flagged"] is True and math.isnan(report["objects"]["A"]["fused_cm3"])
    assert report["objects"]["B"]["flagged"] is True
    assert math.isnan(report["objects"]["C"]["fused_error"])
    assert math.isnan(report["total"]["fused_true_cm3"])  # C, kept, has no truth
    assert report["frames"]["0"]["flagged"] == 0  # the not-found crop is not counted as flagged
    # a frame whose one crop is a huge-σ view: the interval's lower bound stops at 0
    wide = yield_report([_calibrated("D", "0", 10.0, 2.0, 10.0)])["m"]["frames"]["0"]
    assert wide["total_lower_cm3"] == 0.0 and wide["total_upper_cm3"] > 10.0
    # rows without intervals get none of the interval keys
    plain = yield_report([_row("E", "0", 10.0, 10.0)])["m"]
    assert "fused_cm3" not in plain["total"] and "fused_cm3" not in plain["objects"]["E"]
    assert "calibrated_total_cm3" not in plain["frames"]["0"]


def test_markdown_json_and_plot(rows, tmp_path):
    report = yield_report(rows)
    text = yield_markdown(report)
    assert "### m: 3 objects, 4 frames" in text and "### other: 1 objects, 1 frames" in text
    assert "total estimated 235.0 cm³, true 170.0 cm³, total relative volume error **0.0588**" in text
    assert "| T1 | 4 (3) | 110.0 | 15.0 | 120.0 | 0.083 | 0.85 |" in text
    assert "| 0 | 2 (2) | 140.0 | 170.0 |" in text
    calibrated = yield_markdown(yield_report([_calibrated("T1", "0", 100.0, 0.1, 105.0)]))
    assert "fused over views (calibrated, inverse-variance): 100.5 cm³" in calibrated
    assert "0 objects flagged" in calibrated
    paths = write_yield(report, rows, tmp_path / "out")
    assert json.loads(paths["json"].read_text())["m"]["total"]["objects"] == 3
    assert paths["markdown"].read_text() == text
    import matplotlib.image

    assert matplotlib.image.imread(paths["plot"]).shape[:2] == (2 * 400, 1000)  # 10 × 4 inches per method, 100 dpi
    assert np.isfinite(report["m"]["total"]["total_rve"])


def test_method_names_are_compared_by_value_and_unfound_rows_never_count(tmp_path):
    name = "".join(["rans", "ac"])  # equal to "ransac" but another object, as names read from a file are
    rows = [_row("T1", "0", 100.0, 100.0, method="ransac"), _row("T1", "1", 300.0, 100.0, method=name)]
    rows.append({**_row("T1", "2", 0.0, 100.0, method=name, found=False), "volume_cm3": 0.0})  # finite, not found
    # a wide spread: the interquartile range is q3 − q1, not anything that happens to agree with it
    rows += [_row("W", "0", 10.0, 50.0, method=name), _row("W", "1", 100.0, 50.0, method=name)]
    report = yield_report(rows)
    assert list(report) == ["ransac"]
    t1 = report["ransac"]["objects"]["T1"]
    assert (t1["frames"], t1["found"], t1["median_cm3"]) == (3, 2, 200.0)
    assert report["ransac"]["objects"]["W"]["iqr_cm3"] == pytest.approx(77.5 - 32.5)
    from greenhouse_vision.trainers.yield_report import yield_figure

    (_, right) = yield_figure(report, rows).axes  # every crop of the method in its panel, whatever its name object
    assert len(right.collections[0].get_offsets()) == 5


def test_small_volumes_keep_their_intervals_and_all_flagged_leaves_no_truth():
    # a 5 cm³ cherry tomato: its std is below 1 cm³ and its view is still usable
    (small,) = yield_report([_calibrated("C", "0", 5.0, 0.1, 5.0)])["m"]["objects"].values()
    assert small["flagged"] is False and small["fused_cm3"] == pytest.approx(5.0)
    flagged = yield_report([_calibrated("A", "0", 50.0, 0.2, 50.0, flagged=True)])["m"]["total"]
    assert flagged["objects_flagged"] == 1 and flagged["fused_cm3"] == 0.0 and math.isnan(flagged["fused_true_cm3"])


def test_the_figure_plots_each_methods_objects_and_crops(rows, tmp_path):
    from greenhouse_vision.trainers.yield_report import yield_figure

    report = yield_report(rows)
    figure = yield_figure(report, rows)
    assert len(figure.axes) == 4 and tuple(figure.get_size_inches()) == (10, 8)
    left, right = figure.axes[:2]
    # per object with truth: median against true, error bars of half the IQR, the identity line from 0.8·min to 1.2·max
    points, _, (bars,) = left.containers[0].lines
    np.testing.assert_allclose(np.asarray(points.get_xdata(), float), [120.0, 50.0])
    np.testing.assert_allclose(np.asarray(points.get_ydata(), float), [110.0, 50.0])
    segments = bars.get_segments()
    np.testing.assert_allclose([s[:, 1] for s in segments], [[110 - 7.5, 110 + 7.5], [50 - 5.0, 50 + 5.0]])
    (diagonal,) = [line for line in left.get_lines() if line.get_linestyle() == "--"]
    np.testing.assert_allclose(np.asarray(diagonal.get_xdata(), float), [40.0, 144.0])
    np.testing.assert_allclose(np.asarray(diagonal.get_ydata(), float), [40.0, 144.0])
    assert diagonal.get_linewidth() == 1
    # per crop of this method with truth: relative error against distance, −1 for a failed fit
    (scatter,) = right.collections
    expected = [(0.7, -20 / 120), (0.8, -10 / 120), (0.9, 10 / 120), (1.0, -1.0), (0.8, -0.2), (0.8, 0.2)]
    np.testing.assert_allclose(scatter.get_offsets(), expected)
    assert scatter.get_sizes().tolist() == [10.0]
    (zero,) = right.get_lines()
    assert tuple(zero.get_ydata()) == (0, 0) and zero.get_linewidth() == 1
    np.testing.assert_allclose(figure.axes[3].collections[0].get_offsets(), [(0.8, 500 / 120 - 1)])
    one = yield_figure({"m": report["m"]}, rows)  # a single method still gets its two panels
    assert len(one.axes) == 2 and tuple(one.get_size_inches()) == (10, 4)
    again = write_yield(report, rows, tmp_path / "a" / "b")
    assert write_yield(report, rows, tmp_path / "a" / "b") == again  # into an existing folder too

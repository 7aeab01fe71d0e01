"""Known answers where a one-line bug would otherwise pass: each test pins a value computed by hand (or by the
closed form) that the plausible mutation changes."""

import math

import numpy as np
import pytest
import torch

from greenhouse_vision.datasets.annotators import cohen_kappa
from greenhouse_vision.datasets.rgbd import Intrinsics, RGBDFrame
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.models.ransac import RansacEllipsoid
from greenhouse_vision.preprocess import normalise_images
from greenhouse_vision.trainers.evaluation import evaluate_crops, summarize
from greenhouse_vision.trainers.yield_report import yield_report


def test_adaptive_stop_is_the_closed_form_hypothesis_count():
    fitter = RansacEllipsoid(confidence=0.999)
    for count, total in ((80, 100), (50, 100), (95, 100)):
        expected = math.log(1 - 0.999) / math.log(1 - (count / total) ** 9)
        got = fitter.fitter._required(np.array([float(count)]), total)
        assert float(got[0]) == pytest.approx(expected, rel=1e-9)
    assert math.isinf(float(fitter.fitter._required(np.array([-math.inf]), 100)[0]))


def test_local_optimisation_raises_the_inlier_count_on_noisy_clouds():
    crops = [generate_crop(named_set("noisy_segment"), 0, i) for i in range(24)]
    from greenhouse_vision.datasets import collate_crops

    batch = collate_crops(crops, dtype=torch.float64)
    seeds = torch.arange(24)
    count = {"scoring": "count", "rescale": None}  # LO's objective is then the inlier count itself
    plain = RansacEllipsoid(threshold=0.0005, local_optimization=False, refit=False, **count)
    refined = RansacEllipsoid(threshold=0.0005, **count)
    a = plain(batch["points"], batch["mask"], seeds=seeds).num_inliers
    b = refined(batch["points"], batch["mask"], seeds=seeds).num_inliers
    assert (b >= a).all() and (b > a).float().mean() > 0.5  # LO keeps only improvements, and most crops improve


def test_summary_metrics_on_skewed_errors():
    rows = [
        {
            "method": "m",
            "rve": r,
            "true_volume_cm3": t,
            "volume_cm3": v,
            "found": f,
            "iou": float("nan"),
            "seconds": 0.1,
        }
        | {"inlier_precision": float("nan"), "inlier_recall": float("nan")}
        for r, t, v, f in ((0.1, 100.0, 110.0, True), (0.1, 200.0, 180.0, True), (1.0, 50.0, float("nan"), False))
    ]
    summary = summarize(rows)["m"]
    assert summary["median_rve"] == pytest.approx(0.1)  # a mean would say 0.4
    assert summary["mrve"] == pytest.approx(0.4)
    assert summary["total_rve"] == pytest.approx(abs(290 - 350) / 350)  # a failed fit adds 0, not NaN
    assert summary["found_rate"] == pytest.approx(2 / 3)


def test_cohen_kappa_on_an_uneven_hand_computed_example():
    a = ["m", "m", "m", "h"]
    b = ["m", "h", "m", "h"]
    # observed 3/4; chance = P_a(m)·P_b(m) + P_a(h)·P_b(h) = 3/4·1/2 + 1/4·1/2 = 1/2 → κ = (3/4 − 1/2) / (1/2) = 1/2
    assert cohen_kappa(a, b) == pytest.approx(0.5)  # one annotator's frequencies used twice would give 1/3


def test_yield_report_takes_each_fruits_median_over_frames():
    rows = [
        {"method": "m", "object_id": "T1", "frame_id": str(f), "found": True, "volume_cm3": v, "true_volume_cm3": 110.0}
        | {"distance_m": 0.8, "file": f"f{f}.npz"}
        for f, v in enumerate((100.0, 110.0, 200.0))
    ]
    (objects,) = [report["objects"] for report in yield_report(rows).values()]
    assert objects["T1"]["median_cm3"] == pytest.approx(110.0)  # the mean would be 136.7
    assert objects["T1"]["relative_error"] == pytest.approx(0.0)


def test_back_projection_honours_a_depth_scale_other_than_1000():
    k = Intrinsics(4, 3, fx=2.0, fy=2.0, cx=1.5, cy=1.0)
    depth = np.full((3, 4), 4000, np.uint16)
    frame = RGBDFrame(np.zeros((3, 4, 3), np.uint8), depth, k, depth_scale=5000.0)
    points = frame.point_map()
    np.testing.assert_allclose(points[..., 2], 0.8)  # 4000 units at 5000 per metre
    np.testing.assert_allclose(points[0, 0], [(0 - 1.5) / 2 * 0.8, (0 - 1.0) / 2 * 0.8, 0.8], rtol=1e-6)


def test_normalisation_on_known_pixels_in_rgb_order():
    image = np.zeros((2, 2, 3), np.uint8)
    image[0, 0] = (255, 0, 128)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    out = normalise_images([image], mean, std)
    expected = [(1.0 - 0.485) / 0.229, (0.0 - 0.456) / 0.224, (128 / 255 - 0.406) / 0.225]
    np.testing.assert_allclose(out[0, :, 0, 0], expected, rtol=1e-6)  # swapping mean and std, or BGR, fails


def test_evaluate_gives_each_crop_its_own_fit_whatever_the_batch():
    crops = [generate_crop(named_set("realsense_segment"), 0, i) for i in range(12)]
    methods = {"ransac": RansacEllipsoid()}
    one = [r["volume_cm3"] for r in evaluate_crops(crops, methods, batch_size=1, progress=False)]
    many = [r["volume_cm3"] for r in evaluate_crops(crops, methods, batch_size=12, progress=False)]
    assert one == pytest.approx(many, rel=1e-9, nan_ok=True)

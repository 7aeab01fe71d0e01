"""Reference balls fit as spheres (models.fitter.sphere): known answers on caps a depth camera sees, the capture's
depth scale from them, and their path through the API, gv-predict and gv-evaluate."""

import json
import math

import numpy as np
import pytest

from greenhouse_vision.datasets.synthetic.tof import tof_view
from greenhouse_vision.models.fitter.sphere import (
    describe_scale,
    fit_sphere,
    scale_summary,
    sphere_through,
)


def _cap(center, radius, sigma, rng, focal=600.0, scale=1.0):
    """The pixels of a pinhole camera that see the sphere, each at its ray's first crossing, with range noise σ
    along the ray, every point then × ``scale`` (a depth that reads long)."""
    center = np.asarray(center, dtype=np.float64)
    half = int(radius / center[2] * focal) + 3
    cu, cv = (int(center[k] / center[2] * focal) for k in (0, 1))
    uu, vv = np.meshgrid(np.arange(cu - half, cu + half + 1), np.arange(cv - half, cv + half + 1))
    rays = np.stack([uu.ravel() / focal, vv.ravel() / focal, np.ones(uu.size)], 1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    b = rays @ center
    discriminant = b**2 - (center @ center - radius**2)
    hit = discriminant > 0
    ranges = b[hit] - np.sqrt(discriminant[hit]) + rng.normal(0, sigma, hit.sum())
    return rays[hit] * ranges[:, None] * scale


def test_four_points_give_their_sphere_and_coplanar_ones_none():
    rng = np.random.default_rng(0)
    center, radius = np.array([0.1, -0.05, 0.9]), 0.04
    directions = rng.normal(size=(4, 3))
    samples = center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    flat = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1.0]])
    centers, radii = sphere_through(np.stack([samples, flat]))
    assert np.allclose(centers[0], center, atol=1e-9) and radii[0] == pytest.approx(radius, rel=1e-9)
    assert not np.isfinite(radii[1])


@pytest.mark.parametrize("scale", [1.0, 0.97, 1.04])
def test_a_clean_cap_gives_the_diameter_and_a_long_depth_its_scale(scale):
    rng = np.random.default_rng(1)
    points = _cap([0.03, -0.02, 0.8], 0.03, 0.001, rng, scale=scale)
    fit = fit_sphere(points, diameter=0.06)
    assert fit.found and fit.scale == pytest.approx(scale, abs=0.01)
    assert fit.diameter_mm == pytest.approx(60 * scale, rel=0.01)
    assert fit.rms_mm == pytest.approx(1.0 * scale, rel=0.3)  # the noise it was given


def test_mixed_pixels_and_background_behind_the_ball_do_not_inflate_it():
    """Time-of-flight views: a skirt of mixed pixels at the rim between the ball and a background 6 cm behind, and
    the background itself through a mask 2 px generous. The visibility evidence keeps the ball its size; a
    least-squares sphere through every point does not."""
    rng = np.random.default_rng(2)
    ours, naive = [], []
    for _ in range(6):
        view = tof_view(rng, np.full(3, 0.03), rng.uniform(0.9, 1.6), sigma=0.004, back=0.06, generous=2)
        assert ((view.coverage > 0) & (view.coverage < 1)).sum() > 10  # the view has mixed pixels
        fit = fit_sphere(view.points, diameter=0.06)
        ours.append(fit.scale)
        centers, radii = _least_squares_sphere(view.points)
        naive.append(radii / 0.03)
    assert np.median(np.abs(np.array(ours) - 1)) < 0.04, ours
    assert np.median(np.abs(np.array(naive) - 1)) > 2 * np.median(np.abs(np.array(ours) - 1)), naive


def test_the_rim_pixels_that_straddle_the_edge_do_not_shrink_the_ball():
    """At low noise the mixed pixels of the ball's own rim (their depth pulled back towards the background) are
    the bias left: outside the pixel and a half band they are not fit, and the diameter comes out within 1.5 %
    (with them it read 2.6 % small)."""
    rng = np.random.default_rng(4)
    scales = []
    for k in range(8):
        view = tof_view(rng, np.full(3, 0.03), rng.uniform(0.9, 1.9), sigma=0.0015, back=0.06, generous=2)
        scales.append(fit_sphere(view.points, diameter=0.06, seed=k).scale)
    assert abs(np.median(scales) - 1) < 0.015, scales


def _least_squares_sphere(points):
    a = np.concatenate([points, np.ones((len(points), 1))], 1)
    solution, *_ = np.linalg.lstsq(a, -(points**2).sum(1), rcond=None)
    center = -solution[:3] / 2
    return center, math.sqrt(center @ center - solution[3])


def test_a_neighbour_touching_the_ball_is_left_out():
    rng = np.random.default_rng(3)
    ball = _cap([0.0, 0.0, 0.9], 0.03, 0.001, rng)
    neighbour = _cap([0.062, 0.0, 0.92], 0.035, 0.001, rng)  # a fruit beside it, touching
    neighbour = neighbour[neighbour[:, 0] < 0.045]  # what of it the ball's box (±30 mm, a 15 mm margin) holds
    assert len(neighbour) > 0.2 * len(ball)
    fit = fit_sphere(np.concatenate([ball, neighbour]), diameter=0.06)
    assert fit.found and fit.scale == pytest.approx(1.0, abs=0.02)
    assert fit.center[0] == pytest.approx(0.0, abs=0.004)


def test_what_is_no_ball_says_why():
    assert fit_sphere(np.zeros((5, 3)) + [0, 0, 1], 0.06).reason == "5 valid points, fewer than 9"
    rng = np.random.default_rng(4)
    plane = np.stack([rng.uniform(-0.05, 0.05, 400), rng.uniform(-0.05, 0.05, 400), np.full(400, 0.8)], 1)
    plane[:, 2] += rng.normal(0, 0.0005, 400)
    fit = fit_sphere(plane, diameter=0.06)
    assert not fit.found and "plausible size" in fit.reason


def test_the_pixel_pitch_is_read_off_the_rays():
    from greenhouse_vision.models.fitter.sphere import _pixel_pitch

    points = _cap([0.0, 0.0, 0.8], 0.03, 0.0, np.random.default_rng(6), focal=600.0)
    rays = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert _pixel_pitch(rays) == pytest.approx(1 / 600, rel=0.02)  # a pinhole pixel at the optical axis


def test_the_capture_scale_is_the_median_ball():
    summary = scale_summary([1.02, 1.04, None, 1.03, math.nan])
    assert summary["scale"] == pytest.approx(1.03) and summary["found"] == 3 and summary["balls"] == 5
    assert summary["volume_factor"] == pytest.approx(1.03**3) and summary["spread"] == [1.02, 1.04]
    assert "+3.0 %" in describe_scale(summary)
    assert scale_summary([None]) is None and "none could be fit" in describe_scale(None)


@pytest.fixture
def ball_and_fruit(tmp_path):
    from greenhouse_vision.datasets.crops import Crop, save_crop

    rng = np.random.default_rng(5)
    save_crop(tmp_path / "ball.npz", Crop(points=_cap([0.0, 0.02, 0.7], 0.06, 0.001, rng, scale=1.05),
                                          reference_diameter=0.12, frame_id="f0"))  # fmt: skip
    semiaxes = np.array([0.035, 0.03, 0.028])
    fruit = tof_view(rng, semiaxes, 0.8, sigma=0.001, back=0.3, generous=0)
    save_crop(tmp_path / "fruit.npz", Crop(points=fruit.points, volume=fruit.volume, frame_id="f0"))
    return tmp_path


def test_a_ball_crop_is_fit_as_a_sphere_by_any_model_and_gives_the_scale(ball_and_fruit):
    from greenhouse_vision.api import capture_scale, load

    results = {r.source.rsplit("/", 1)[-1]: r for r in load("ransac").predict(ball_and_fruit)}
    ball, fruit = results["ball.npz"], results["fruit.npz"]
    assert ball.found and ball.reference_diameter_mm == pytest.approx(120.0)
    assert ball.reference_scale == pytest.approx(1.05, abs=0.01)
    assert ball.volume_cm3 == pytest.approx(4 / 3 * math.pi * (ball.fitted_diameter_mm / 20) ** 3)
    assert fruit.reference_diameter_mm is None and fruit.found
    assert capture_scale(list(results.values()))["scale"] == pytest.approx(1.05, abs=0.01)
    assert capture_scale([fruit]) is None


def test_predict_and_evaluate_report_the_scale_and_keep_balls_out_of_the_fruit(ball_and_fruit, tmp_path, capsys):
    from greenhouse_vision import evaluate, predict

    out = tmp_path / "pred"
    assert predict.main(["--model", "ransac", str(ball_and_fruit), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "1 of 1 crops with a volume" in printed and "reference balls: 1 of 1 fit" in printed
    assert json.loads((out / "reference.json").read_text())["scale"] == pytest.approx(1.05, abs=0.01)
    report = tmp_path / "eval.json"
    code = evaluate.main(["--data", str(ball_and_fruit), "--methods", "ransac", "--no-progress", "--json", str(report)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| reference ball |" in printed and "1 crops from" in printed
    saved = json.loads(report.read_text())
    assert saved["reference_balls"]["summary"]["scale"] == pytest.approx(1.05, abs=0.01)
    assert saved["num_crops"] == 1


def test_boxes_mark_reference_balls(tmp_path):
    from greenhouse_vision.datasets.rgbd import read_boxes

    boxes = tmp_path / "boxes.csv"
    boxes.write_text("frame,x1,y1,x2,y2,object_id,class,diameter_mm\nf0,1,1,9,9,ball,,60\nf0,2,2,8,8,t1,tomato,\n")
    read = read_boxes(boxes)["f0"]
    assert read[0].diameter_mm == 60.0 and read[1].diameter_mm is None
    boxes.write_text("frame,x1,y1,x2,y2,object_id,diameter_mm\nf0,1,1,9,9,ball,0.06\n")
    with pytest.raises(ValueError, match="diameter_mm is a ball's diameter in mm"):
        read_boxes(boxes)

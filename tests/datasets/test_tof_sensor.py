"""The time-of-flight depth model: shot noise against amplitude and sunlight, mixed pixels, multipath, registration."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from greenhouse_vision.datasets.crops import CropError, load_crop, save_crop
from greenhouse_vision.datasets.synthetic import named_set
from greenhouse_vision.datasets.synthetic.raycast import BACKGROUND, FRUIT, OUTLIER
from greenhouse_vision.datasets.synthetic.realistic import (
    RealisticRandomisation,
    SceneConfig,
    realistic_random_crop,
    render_realistic,
)
from greenhouse_vision.datasets.synthetic.sensor import MEASURED, MIXED
from greenhouse_vision.datasets.synthetic.sets import generate_crop
from greenhouse_vision.datasets.synthetic.tof_sensor import AZURE_NFOV, ToF, measure_tof, register_nearest

QUIET = ToF(sigma=0.0, multipath=0.0, scale_error=0.0, depth_unit=0.0, supersample=1)


def _plane(depth: float, size=(40, 40), label=BACKGROUND):
    return np.full(size, depth), np.full(size, label), np.ones(size), np.ones(size)


@pytest.mark.parametrize(("depth", "ambient", "expected"), [(1.0, 0.0, 1.0), (2.0, 0.0, 2.0), (1.0, 8.0, 3.0)])
def test_shot_noise_grows_with_range_and_with_sunlight(depth, ambient, expected):
    # σ = sigma · √(A + B) / A, A = 1 for reflectivity 0.5 head-on at 1 m: 2× at 2 m (A = ¼), 3× under B = 8 at 1 m
    sensor = replace(QUIET, sigma=0.002, ambient=ambient, reflectivity={BACKGROUND: 0.5})
    r, label, cos, norm = _plane(depth, (200, 200))
    z, code, _ = measure_tof(r, label, cos, norm, sensor, 500.0, np.random.default_rng(0))
    assert np.nanstd(z) == pytest.approx(0.002 * expected, rel=0.03)
    assert np.nanmean(z) == pytest.approx(depth, abs=1e-3) and (code == MEASURED).all()
    assert sensor.depth_rms(depth) == pytest.approx(0.002 * expected)


def test_a_darker_surface_is_noisier_and_too_weak_a_return_is_invalid():
    sensor = replace(QUIET, sigma=0.002)
    r, label, cos, norm = _plane(1.0, (200, 200))
    dark = replace(sensor, reflectivity={BACKGROUND: 0.125})  # a quarter of the light: twice the noise indoors
    z, _, _ = measure_tof(r, label, cos, norm, dark, 500.0, np.random.default_rng(1))
    assert np.nanstd(z) == pytest.approx(0.004, rel=0.03)
    weak = replace(sensor, min_amplitude=0.3)  # the SDK drops a return below its confidence threshold
    z, _, _ = measure_tof(
        r, label, cos, norm, replace(weak, reflectivity={BACKGROUND: 0.1}), 500.0, np.random.default_rng(1)
    )
    assert np.isnan(z).all()


def test_an_edge_pixel_mixes_the_two_ranges_by_amplitude():
    # 2 × 2 sub-samples per pixel: the middle column of pixels is half fruit at 1.0 m, half background at 1.3 m
    s = 2
    r = np.full((4, 6), 1.3)
    label = np.full((4, 6), BACKGROUND)
    r[:, :3], label[:, :3] = 1.0, FRUIT
    sensor = replace(QUIET, supersample=s, reflectivity={FRUIT: 0.5, BACKGROUND: 0.5})
    z, code, dominant = measure_tof(r, label, np.ones((4, 6)), np.ones((2, 3)), sensor, 500.0, np.random.default_rng(0))
    a_fruit, a_back = 1 / 1.0**2, 1 / 1.3**2
    assert z[:, 0] == pytest.approx(1.0) and z[:, 2] == pytest.approx(1.3)
    assert z[:, 1] == pytest.approx((a_fruit * 1.0 + a_back * 1.3) / (a_fruit + a_back))  # nearer to the fruit
    assert (code[:, 1] == MIXED).all() and (code[:, [0, 2]] == MEASURED).all()
    assert (dominant[:, 1] == FRUIT).all() and (dominant[:, 2] == BACKGROUND).all()


def test_multipath_pushes_the_bottom_of_a_pocket_back_and_leaves_a_lone_plane_alone():
    sensor = replace(QUIET, multipath=0.5, multipath_window=0.04)  # 20 pixels at 1 m for a 500-pixel focal length
    r, label, cos, norm = _plane(1.0, (30, 60))
    alone, _, _ = measure_tof(r, label, cos, norm, sensor, 500.0, np.random.default_rng(0))
    assert np.allclose(alone, 1.0)
    pocket = r.copy()
    pocket[:, :15] = 0.98  # a nearer surface 2 cm in front, beside the pixels of columns 15 on
    z, _, _ = measure_tof(pocket, label, cos, norm, sensor, 500.0, np.random.default_rng(0))
    row = z[15]
    assert row[15] > row[25] > 1.0 and np.allclose(z[:, 40:], 1.0)  # late light from beside the step, within reach
    assert row[15] < 1.0 + 2 * 0.02  # at most the round trip's extra path
    assert np.allclose(z[:, :15], 0.98)  # the nearer surface has nothing in front of it


def test_registration_gives_each_colour_pixel_the_depth_pixel_under_it():
    rows, cols, us, vs = register_nearest((3, 4), 2.0, (10, 20))
    assert list(us) == list(range(19, 28)) and list(vs) == list(range(39, 46))
    assert list(cols) == [min(math.floor(u / 2 + 0.5) - 10, 3) for u in us]
    assert np.bincount(cols).tolist() == [2, 2, 2, 3] and np.bincount(rows).tolist() == [2, 2, 3]


def test_a_rendered_time_of_flight_crop_keeps_its_grid_and_its_mixed_rim():
    scene = SceneConfig(leaf=0, neighbour=0, stem=0, background=1.0, mask=1.0, mask_dilation=(3, 3), box_jitter=0)
    sensor = ToF(sigma=0.0, multipath=0.0, scale_error=0.0, register=2.0)
    out = render_realistic(scene, sensor, AZURE_NFOV, torch.Generator().manual_seed(3), depth=1.2)
    points, pixels, label = out["points"].numpy(), out["pixels"], out["label"].numpy()
    assert out["sensor"] == "tof" and pixels.shape == (len(points), 2)
    # the colour grid: x/z = (u / register − cx) / fx for every point
    u = (points[:, 0] / points[:, 2] * AZURE_NFOV.fx + AZURE_NFOV.cx) * 2.0
    assert np.abs(u - pixels[:, 0]).max() < 1e-6
    # the generous mask holds mixed pixels (outliers) whose depth lies between the fruit and the board behind it
    fruit_z, back_z = points[label == FRUIT, 2], points[label == BACKGROUND, 2]
    mixed = points[label == OUTLIER, 2]
    assert len(mixed) > 20 and len(back_z) > 0
    assert (mixed > fruit_z.min() - 1e-3).all() and (mixed < back_z.max() + 1e-3).all()
    crop = generate_crop(named_set("realistic_tof"), 0, 1)
    assert crop.sensor == "tof" and crop.pixels is not None and crop.pixels.dtype == np.int32


def test_the_randomisation_keeps_its_stereo_crops_whatever_the_time_of_flight_share():
    base, mixed = RealisticRandomisation(), RealisticRandomisation(tof=0.5, tof_supersample=2)
    kinds = []
    for index in range(8):
        one = realistic_random_crop(base, torch.Generator().manual_seed(index))
        other = realistic_random_crop(mixed, torch.Generator().manual_seed(index))
        kinds.append(other["sensor"])
        if other["sensor"] == "stereo":
            assert torch.equal(one["points"], other["points"])
        else:
            assert math.isfinite(float(other["points"][:, 2].max())) and other["points"][:, 2].max() < 2.6
    assert set(kinds) == {"stereo", "tof"}
    with pytest.raises(ValueError, match="tof_register"):
        RealisticRandomisation(tof_register=(0.5, 1.0))


def test_the_sensor_tag_round_trips_and_is_checked(tmp_path):
    crop = generate_crop(named_set("realistic"), 0, 0)
    assert crop.sensor == "stereo"
    assert load_crop(save_crop(tmp_path / "a.npz", crop)).sensor == "stereo"
    crop.sensor = "lidar"
    with pytest.raises(CropError, match="'sensor' must be one of"):
        load_crop(save_crop(tmp_path / "b.npz", crop))


def test_a_set_takes_only_its_own_kind_of_sensor_model():
    from greenhouse_vision.datasets.synthetic.sensor import D435

    with pytest.raises(ValueError, match="realistic_tof is a tof set"):
        generate_crop(named_set("realistic_tof"), 0, 0, sensor=D435())
    # a mapping changes the set's own model: the same scene, stronger sunlight, noisier
    calm = generate_crop(named_set("realistic_tof"), 0, 2, sensor={"ambient": 0.0})
    sunny = generate_crop(named_set("realistic_tof"), 0, 2, sensor={"ambient": 6.0})
    assert len(calm.points) == len(sunny.points) and not np.allclose(calm.points, sunny.points)

"""A crop's domain (greenhouse_vision.domain) and what a calibration does outside its own: known answers for the
features, the widening and the reasons, and the intervals' coverage beyond the calibrated distances."""

import math

import numpy as np
import pytest

from greenhouse_vision.datasets.synthetic.tof import tof_view
from greenhouse_vision.domain import MAX_WIDEN, assess, crop_domain, domain_ranges, merge_ranges
from greenhouse_vision.trainers.calibration import apply_calibrations, calibrate, uncertainty_summary
from greenhouse_vision.uncertainty import Calibration, fit_calibration


@pytest.mark.parametrize("sigma", [0.0015, 0.004, 0.008])
def test_the_noise_read_off_a_crop_is_the_cameras(sigma):
    rng = np.random.default_rng(0)
    view = tof_view(rng, np.array([0.035, 0.03, 0.028]), 1.0, sigma=sigma, back=0.5, generous=0)
    domain = crop_domain(view.points)
    depth = domain["distance_m"]
    assert depth == pytest.approx(float(np.median(view.points[:, 2])))
    assert domain["noise_mm"] == pytest.approx(sigma * depth * 1000, rel=0.15)
    assert domain["points"] == len(view.points)
    assert 45 < domain["extent_mm"] < 70  # the fruit's 60–70 mm across, its 5–95 % range
    assert math.isnan(crop_domain(view.points[:40])["noise_mm"])  # 40 points: 11-point neighbourhoods span it


def test_outside_the_range_the_interval_widens_by_the_physics_power():
    ranges = {"distance_m": [0.3, 1.3], "points": [200.0, 4000.0], "noise_mm": [1.0, 4.0]}
    assert assess({"distance_m": 0.8, "points": 900, "noise_mm": 2.0}, ranges) == (1.0, [])
    widen, reasons = assess({"distance_m": 1.95, "points": 900, "noise_mm": 2.0}, ranges)
    assert widen == pytest.approx(1.5**2) and reasons == ["distance 1.95 m above the calibrated 0.30–1.30 m"]
    widen, reasons = assess({"distance_m": 0.8, "points": 50, "noise_mm": 8.0}, ranges)
    assert widen == pytest.approx(math.sqrt(200 / 50) * 2.0) and len(reasons) == 2
    widen, reasons = assess({"distance_m": 0.8, "points": 40_000, "noise_mm": 2.0}, ranges)
    assert widen == 1.0 and reasons == ["points 40000 above the calibrated 200–4000"]  # told, not widened
    assert assess({"distance_m": float("nan")}, ranges) == (1.0, [])
    # a 12-point crop's plane fits it exactly: its noise reads ~0, and the widening stops at MAX_WIDEN
    widen, reasons = assess({"distance_m": 0.8, "points": 12, "noise_mm": 1e-9}, ranges)
    assert widen == MAX_WIDEN and len(reasons) == 2


def test_ranges_and_their_union():
    rows = [{"distance_m": d, "points": 100.0} for d in np.linspace(0.3, 1.3, 201)]
    ranges = domain_ranges(rows)
    assert ranges["distance_m"] == pytest.approx([0.305, 1.295]) and "noise_mm" not in ranges
    assert domain_ranges(rows[:5]) == {}  # too few crops to say
    assert merge_ranges({"distance_m": [0.3, 1.3]}, {"distance_m": [0.9, 1.9], "points": [1, 2]}) == {
        "distance_m": [0.3, 1.9],
        "points": [1, 2],
    }


def _rows(count, seed, distance):
    """One method whose log error grows with distance as a stereo camera's depth noise does (σ ∝ z²)."""
    rng = np.random.default_rng(seed)
    rows = []
    for index in range(count):
        z = rng.uniform(*distance)
        true = rng.uniform(50, 300)
        volume = true * math.exp(0.06 * (z / 0.8) ** 2 * rng.normal())
        rows.append(
            {
                "index": index,
                "method": "fit",
                "found": True,
                "volume_cm3": volume,
                "true_volume_cm3": true,
                "distance_m": z,
                "num_points": 800,
                "u_log_points": math.log(800),
                "u_log_distance": math.log(z),  # as every method's rows carry it (crop_features)
                "d_distance_m": z,
                "d_points": 800.0,
            }
        )
    return rows


def test_beyond_the_calibrated_distances_the_intervals_widen_and_say_why():
    calibration = calibrate(_rows(2000, 0, (0.3, 1.3)), ensemble=False)["fit"]
    assert calibration.domain["distance_m"][1] == pytest.approx(1.3, abs=0.01)
    far = _rows(1000, 1, (1.4, 2.0))
    apply_calibrations(far, {"fit": calibration})
    widened = uncertainty_summary(far)["fit"]["coverage"]
    assert all(r["outside"] and r["outside"].startswith("distance") for r in far)
    blind = Calibration(**{**calibration.to_dict(), "domain": {}})  # the same calibration, no domain recorded
    plain = _rows(1000, 1, (1.4, 2.0))
    apply_calibrations(plain, {"fit": blind})
    unwidened = uncertainty_summary(plain)["fit"]["coverage"]
    assert all(r["outside"] is None for r in plain)
    assert unwidened < 0.8 and widened > 0.85, (unwidened, widened)  # σ ∝ z²: the widening restores it
    near = _rows(500, 2, (0.4, 1.2))
    apply_calibrations(near, {"fit": calibration})
    assert sum(r["outside"] is not None for r in near) == 0


def test_a_domain_is_stored_checked_and_read_back():
    rng = np.random.default_rng(3)
    log_true = rng.normal(5, 0.5, 100)
    domain = {"distance_m": rng.uniform(0.3, 1.3, 100), "points": rng.uniform(100, 900, 100)}
    calibration = fit_calibration("m", log_true + rng.normal(0, 0.1, 100), log_true, {}, domain=domain)
    assert set(calibration.domain) == {"distance_m", "points"}
    again = Calibration.from_dict(calibration.to_dict())
    assert again.domain == calibration.domain
    with pytest.raises(ValueError, match="domain.distance_m is"):
        Calibration.from_dict({**calibration.to_dict(), "domain": {"distance_m": [1.3, 0.3]}})
    with pytest.raises(ValueError, match="not a domain feature"):
        Calibration.from_dict({**calibration.to_dict(), "domain": {"colour": [0, 1]}})
    far = {"distance_m": np.array([0.8, 2.6]), "points": np.array([500.0, 500.0])}
    predicted = calibration.predict(np.array([5.0, 5.0]), {}, far)
    assert predicted["widen"][0] == 1.0 and predicted["widen"][1] == pytest.approx(
        (2.6 / calibration.domain["distance_m"][1]) ** 2
    )
    assert predicted["sigma"][1] == pytest.approx(predicted["sigma"][0] * predicted["widen"][1])
    assert calibration.outside(far, 2)[0] == [] and "distance 2.60 m above" in calibration.outside(far, 2)[1][0]
    assert predicted["outside"] == calibration.outside(far, 2)  # predict reports the reasons it widened by

"""The hard fitter (`models.fitter.RansacFitter`) on its own: known answers, every setting, seeds and errors.

The literal references it is held to (the thesis's loop, the ops' formulas) are in `tests.models.fitter.naive`;
here, what a fit must be under each setting changed from its default.
"""

import math

import numpy as np
import pytest

from greenhouse_vision.models import fitter as fitter_module
from greenhouse_vision.models.fitter import (
    DEFAULTS,
    FRUIT_SEMIAXES,
    FitterSettings,
    RansacFitter,
    central_components,
    crop_seed,
)
from greenhouse_vision.models.fitter import polish as polish_module
from greenhouse_vision.models.fitter.result import STATUS_NO_ELLIPSOID, STATUS_TOO_FEW
from greenhouse_vision.trainers.evaluation import crop_seed as evaluation_seed


def _surface(rng, points=300, noise=0.001, semiaxes=(0.035, 0.03, 0.028), depth=0.7, outliers=0.0):
    """The camera-facing half of an ellipsoid ``depth`` metres away, with Gaussian noise and uniform outliers."""
    direction = rng.normal(size=(points, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    direction[:, 2] = -np.abs(direction[:, 2])
    cloud = np.array([0.0, 0.0, depth]) + direction * np.array(semiaxes) + rng.normal(0, noise, (points, 3))
    count = int(outliers * points)
    if count:
        cloud[:count] = cloud.mean(0) + rng.uniform(-0.06, 0.06, (count, 3))
    return cloud


def _cluttered(rng):
    """A fruit, a board 5 cm behind it and a neighbour's edge: what a detector's box holds."""
    fruit = _surface(rng, 260, noise=0.0015)
    board = np.column_stack([rng.uniform(-0.06, 0.06, 150), rng.uniform(-0.06, 0.06, 150), np.full(150, 0.75)])
    neighbour = _surface(rng, 80, semiaxes=(0.03, 0.03, 0.03), depth=0.72) + np.array([0.07, 0.0, 0.0])
    return np.concatenate([fruit, board + rng.normal(0, 0.001, board.shape), neighbour])


@pytest.fixture(scope="module")
def crops():
    rng = np.random.default_rng(11)
    return [
        _surface(rng),
        _surface(rng, noise=0.003, outliers=0.2),
        _surface(rng, 700, noise=0.002, depth=1.1),  # more than score_points and the segmenter's max_points
        _cluttered(rng),
        _cluttered(rng),
        _surface(rng, 8),  # too few points
        _surface(rng, 300, noise=0.012),  # so noisy that only 2τ, not τ, explains enough of it
        np.column_stack([rng.uniform(-0.05, 0.05, (200, 2)), np.full(200, 0.8)]),  # a flat board: no ellipsoid
        _surface(rng, 300, noise=0.001, depth=0.0),  # an object-centred frame: no camera, no ray-noise residual
    ]


def test_one_seed_rule_and_the_settings_constants():
    crop = type("C", (), {"points": np.arange(30.0).reshape(10, 3)})()
    assert crop_seed(crop.points, 4) == evaluation_seed(crop, 4) and crop_seed(crop.points) == evaluation_seed(crop)
    assert fitter_module.DEFAULTS == FitterSettings().as_dict() and "dim" not in fitter_module.DEFAULTS


def test_the_final_size_check_holds_the_smallest_semiaxis_to_the_bounds():
    semiaxes = np.array(
        [
            [0.05, 0.04, 0.02],
            [0.05, 0.04, 0.012],
            [0.061, 0.04, 0.03],
            [0.045, 0.02, 0.0152],
            [0.03, 0.02, 0.99 * 0.015],
            [0.03, 0.02, 0.012],
            [0.05, 0.03, np.nan],
            [0.03, 0.025, 0.02],
        ]
    )
    answers = []
    for settings in ({"fruit": None, "max_axis_ratio": 3.0, "min_semiaxis": 0.015, "max_semiaxis": 0.06}, {}):
        fitter = RansacFitter(settings)
        answers += [fitter._plausible(row) for row in semiaxes]
    # ratio 3 and 15-60 mm (1 % slack), then the defaults: ratio 2 and "any" fruit's 6-80 mm
    assert answers[:8] == [True, False, False, True, True, False, False, True]
    assert answers[8:] == [False] * 7 + [True]


def test_segmenting_a_crop_without_valid_points_gives_empty_components():
    empty = central_components(np.full((12, 3), np.nan), candidates=2)
    assert empty.shape == (2, 12) and not empty.any()
    masked = central_components(np.random.default_rng(0).normal(size=(12, 3)), np.zeros(12, bool))
    assert masked.shape == (1, 12) and not masked.any()


SETTINGS = [
    {},
    {"scoring": "count", "threshold": 0.002},
    {"segment": False, "fruit": None},
    {"residual": "algebraic"},
    {"depth_noise": 0.004, "score_points": 100},
    {"local_optimization": False, "refit": False, "rescale": None},
    {"confidence": None, "num_hypotheses": 150},
    {"fruit": "tangerine", "lo_candidates": 2, "lo_iterations": 1, "segment_candidates": 1},
    {"max_axis_ratio": 1.3, "min_explained": 0.0},
    {"restarts": 3},
    {"restarts": 2, "segment": False},
    {"max_crop_extent": 1.0},  # tight enough to drop many hypotheses of these crops
    {"max_crop_extent": None},
    {"rescale_window": 1.0},  # never read the noise wider than τ (the default does, where k·σ̂ reaches τ)
    {"rescale_window": 1.5, "threshold": 0.0015},  # a tight τ: most crops read their noise wider
    {"grazing": 0.0},  # a depth image's noise along the rays (the residual's ray terms)
    {"grazing": 0.5, "lateral_noise": 0.1, "scoring": "count"},
    {"grazing": 0.0, "residual": "algebraic"},  # the ray noise is the Sampson residual's: algebraic ignores it
    {"geometric": True},  # the robust geometric refinement on the crop's inliers
    {"geometric": True, "segment": False, "restarts": 2},
    {"geometric": True, "residual": "algebraic"},  # the refinement is the Sampson distance's: not for algebraic
    {"roundness": None},  # the fit's own depth along the line of sight
    {"roundness": 0.03, "roundness_noise": 10.0},  # a strong pull towards the silhouette's sphere
    {"roundness": 0.1, "geometric": False, "restarts": 2},  # the prior without the refinement, per restart
]


@pytest.mark.parametrize("settings", SETTINGS, ids=lambda s: ",".join(s) or "defaults")
def test_every_setting_gives_consistent_fits_whatever_the_chunking(settings, crops):
    """Under each setting: a found fit is a plausible ellipsoid whose volume is its semi-axes', its inliers are
    finite points of the crop, a failure says why with NaN fields, and scoring in uneven chunks of hypotheses
    gives the same fit (the adaptive stop is the same hypothesis)."""
    fitter = RansacFitter(settings)
    chunked = RansacFitter(settings, chunk_elements=37)  # a few hypotheses per chunk
    loosest = fitter.max_axis_ratio  # a segmented crop's central component is tried once more, looser
    if fitter.segment and fitter.relaxed_axis_ratio:
        loosest = max(loosest, fitter.relaxed_axis_ratio)
    bounds = RansacFitter(settings, max_axis_ratio=loosest)
    found = 0
    for seed, crop in enumerate(crops):
        fit = fitter.fit(crop, seed)
        other = chunked.fit(crop, seed)
        assert (other.found, other.status, other.num_hypotheses) == (fit.found, fit.status, fit.num_hypotheses)
        assert np.array_equal(other.inliers, fit.inliers) and (other.volume == fit.volume or not fit.found)
        assert fit.inliers.shape == (len(crop),) and not fit.inliers[~np.isfinite(crop).all(1)].any()
        if fit.found:
            found += 1
            assert fit.reason is None and bounds._plausible(fit.semiaxes)
            assert fit.volume == pytest.approx(4 / 3 * math.pi * np.prod(fit.semiaxes), rel=1e-9)
            assert np.allclose(fit.rotation.T @ fit.rotation, np.eye(3), atol=1e-9)
            assert np.linalg.det(fit.rotation) == pytest.approx(1.0)
            assert (np.diff(fit.semiaxes) <= 0).all() and fit.num_inliers >= 9
        else:
            assert math.isnan(fit.volume) and not fit.inliers.any() and fit.reason
    assert found >= 3  # the settings saw real fits, not only failures


def _ring(count: int, inner: float, outer: float) -> np.ndarray:
    """``count`` points of a flat annulus ``inner``–``outer`` metres from the origin in the x–y plane."""
    rng = np.random.default_rng(11)
    angle, radius = 2 * np.pi * rng.random(count), np.sqrt(inner**2 + (outer**2 - inner**2) * rng.random(count))
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(count)], 1)


def test_known_answers_on_its_own():
    rng = np.random.default_rng(5)
    semiaxes = (0.04, 0.032, 0.03)
    crop = _surface(rng, 400, noise=0.001, semiaxes=semiaxes, outliers=0.15)
    # the fitter's own depth (the round-fruit prior draws this oblate view, short axis to the camera, 3 % rounder)
    fit = RansacFitter(roundness=None).fit(crop, seed=3)
    assert fit.found and fit.reason is None
    assert fit.volume == pytest.approx(4 / 3 * math.pi * np.prod(semiaxes), rel=0.05)
    assert fit.semiaxes == pytest.approx(sorted(semiaxes, reverse=True), rel=0.08)
    assert fit.center == pytest.approx([0.0, 0.0, 0.7], abs=0.004)
    # the outliers (the first 15 %) are not inliers; most of the surface is
    assert fit.inliers[:60].mean() < 0.3 and fit.inliers[60:].mean() > 0.8
    # the adaptive stop: a clean crop needs far fewer than the 1000 hypotheses
    clean = RansacFitter().fit(_surface(rng, 400, noise=0.0003), seed=1)
    assert clean.found and clean.num_hypotheses < 200
    # the same crop and seed give the same fit; fit_many seeds each crop by its own points
    again = RansacFitter(roundness=None).fit(crop, seed=3)
    assert again.volume == fit.volume and np.array_equal(again.inliers, fit.inliers)
    alone = RansacFitter().fit_many([crop])[0]
    beside = RansacFitter().fit_many([clean_crop := _surface(rng, 300), crop])[1]
    assert alone.volume == beside.volume and len(clean_crop) == 300
    # fit_many mixes its seed with each crop's checksum
    reseeded = RansacFitter().fit_many([crop], seed=1)[0]
    assert reseeded.volume == RansacFitter().fit(crop, crop_seed(crop, 1)).volume != alone.volume
    # the repr names what differs from the defaults (the fruit's bounds are derived, not settings)
    assert repr(RansacFitter()) == "RansacFitter()"
    assert repr(RansacFitter(fruit="tomato", threshold=0.002)) == "RansacFitter(threshold=0.002, fruit='tomato')"
    assert RansacFitter(fruit="tomato").min_semiaxis == FRUIT_SEMIAXES["tomato"][0]
    assert RansacFitter(fruit="tomato").settings.min_semiaxis is None  # the bound is derived, not a setting


def test_chunking_does_not_change_the_fit():
    rng = np.random.default_rng(7)
    crop = _surface(rng, 300, noise=0.001, outliers=0.1)
    whole = RansacFitter(confidence=None, num_hypotheses=300).fit(crop, seed=2)
    for chunk_elements in (300 * 37, 300 * 64 + 1):  # uneven chunks of 37 and 64 hypotheses
        chunked = RansacFitter(confidence=None, num_hypotheses=300, chunk_elements=chunk_elements).fit(crop, seed=2)
        assert chunked.volume == whole.volume and np.array_equal(chunked.inliers, whole.inliers)


def test_failures_say_why():
    rng = np.random.default_rng(2)
    few = RansacFitter().fit(_surface(rng, 6))
    assert not few.found and few.status == STATUS_TOO_FEW and few.reason == "too few valid points"
    # every hypothesis drawn (none of them valid), nothing dropped or inlying
    assert (few.num_hypotheses, few.num_valid_hypotheses, few.num_dropped_points, few.num_inliers) == (1000, 0, 0, 0)
    flat = np.column_stack([rng.uniform(-0.05, 0.05, (200, 2)), np.full(200, 0.8)])
    board = RansacFitter().fit(flat)
    assert not board.found and board.status == STATUS_NO_ELLIPSOID
    nan_rows = _surface(rng, 200)
    nan_rows[:5] = np.nan
    assert RansacFitter().fit(nan_rows).num_dropped_points == 5
    with pytest.raises(ValueError, match=r"unknown fitter settings \['thresold'\] \(did you mean 'threshold'\?\)"):
        RansacFitter(thresold=0.002)
    with pytest.raises(ValueError, match="shape \\(N, 3\\)"):
        RansacFitter().fit(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="fruit must be one of"):
        RansacFitter(fruit="melon")
    with pytest.raises(ValueError, match="ellipsoids only"):
        RansacFitter(dim=2)
    for bad in (0.5, float("inf"), True):  # a finite number ≥ 1, not a bool
        with pytest.raises(ValueError, match="rescale_window must be a number ≥ 1 and finite"):
            RansacFitter(rescale_window=bad)
    with pytest.raises(ValueError, match="restarts must be an integer ≥ 1"):
        RansacFitter(restarts=True)


def test_when_the_central_component_gives_no_fit_it_is_tried_looser_first(monkeypatch):
    """The central component once more at relaxed_axis_ratio before the next component."""
    crop = _cluttered(np.random.default_rng(5))
    calls, real_fit = [], RansacFitter._fit

    def strict_fails_on_the_first(self, points, mask, seed, window=None):
        fit = real_fit(self, points, mask, seed, window)
        first = bool(mask[:260].mean() > 0.9)  # the fruit's points come first in the crop
        calls.append(("fruit" if first else "other", self.max_axis_ratio, self.filters[0]))
        if first and self.max_axis_ratio == 2.0:
            fit.found, fit.status = False, STATUS_NO_ELLIPSOID
        return fit

    monkeypatch.setattr(RansacFitter, "_fit", strict_fails_on_the_first)
    fit = RansacFitter().fit(crop, seed=1)
    assert calls == [("fruit", 2.0, 2.0), ("fruit", 2.5, 2.5)] and fit.found
    assert fit.volume == pytest.approx(4 / 3 * math.pi * 0.035 * 0.03 * 0.028, rel=0.15)
    calls.clear()
    RansacFitter(relaxed_axis_ratio=None).fit(crop, seed=1)
    assert calls[0] == ("fruit", 2.0, 2.0) and calls[1][0] == "other" and {c[1] for c in calls} == {2.0}


def test_the_extent_bounds_pieces_known_widths(crops):
    """The crop's angular window (inf in an object-centred frame) and a fit's silhouette widths."""
    assert np.isfinite(fitter_module.crop_window(crops[0], np.ones(len(crops[0]), bool))).all()
    centred = crops[0] - np.array([0.0, 0.0, 0.7])
    assert np.isinf(fitter_module.crop_window(centred, np.ones(len(crops[0]), bool))).all()
    # an ellipsoid 2 m away, semi-axes 40 / 30 / 20 mm along z / x / y (the rotation's columns; not symmetric, so a
    # transposed rotation would show): 2 · 30 mm / 2 m = 0.03 wide, 2 · 20 mm / 2 m = 0.02 tall
    rotation = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    center, semiaxes = np.array([0.1, 0.0, 2.0]), np.array([0.04, 0.03, 0.02])
    assert fitter_module.silhouette_widths(center, semiaxes, rotation) == pytest.approx([0.03, 0.02])
    assert np.isinf(fitter_module.silhouette_widths(-center, semiaxes, rotation)).all()


def test_the_roundness_prior_starts_from_the_fit_the_refinement_kept(crops, monkeypatch):
    """A refinement the filters reject leaves the unrefined fit, and the prior starts from that one (the same fits
    as without the refinement)."""
    expected = [RansacFitter(geometric=False).fit(crop, seed) for seed, crop in enumerate(crops)]

    def rejected(points, design, start, scale_sq, iterations=6):  # a 30× longer first axis: no plausible fruit
        wrong = -start / start[-1]
        wrong[0] = wrong[0] / 900
        return wrong, True

    monkeypatch.setattr(polish_module, "geometric_refine", rejected)
    got = [RansacFitter().fit(crop, seed) for seed, crop in enumerate(crops)]
    assert any(f.found for f in expected)
    for a, b in zip(got, expected):
        assert a.found == b.found and (not a.found or a.volume == pytest.approx(b.volume, rel=1e-9))


def test_the_fitter_imports_and_fits_without_torch():
    """The robot's runtime has no torch: the fitter's package (and `greenhouse_vision.models` above it) must not
    import it."""
    import subprocess
    import sys

    probe = (
        "import sys\n"
        "sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from greenhouse_vision.models.fitter import RansacFitter\n"
        "rng = np.random.default_rng(0)\n"
        "d = rng.normal(size=(300, 3)); d /= np.linalg.norm(d, axis=1, keepdims=True); d[:, 2] = -abs(d[:, 2])\n"
        "fit = RansacFitter().fit(np.array([0, 0, 0.7]) + 0.03 * d, 0)\n"
        "print(fit.found, round(fit.volume * 1e6, 1))\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    found, volume = done.stdout.split()
    assert found == "True" and float(volume) == pytest.approx(4 / 3 * math.pi * 27, rel=0.02)


def test_the_settings_say_what_reproduces_the_fitter_before_them_and_when_they_act():
    """What the calibration files' checks read: a file that lacks ``free_space`` describes the fitter without it
    (so today's default must be noted), one that lacks ``lateral_noise`` is silent while ``grazing`` is 1."""
    from dataclasses import MISSING

    from greenhouse_vision.calibration_files import _absent_matters

    assert FitterSettings.before("free_space") is None and FitterSettings.before("threshold") is MISSING
    assert _absent_matters("free_space", DEFAULTS) and not _absent_matters(
        "free_space", {**DEFAULTS, "free_space": None}
    )
    assert not _absent_matters("lateral_noise", DEFAULTS) and _absent_matters(
        "lateral_noise", {**DEFAULTS, "grazing": 0.5}
    )
    assert not _absent_matters("free_space_margin", {**DEFAULTS, "free_space": None})
    assert _absent_matters("threshold", DEFAULTS)  # an original setting always matters
    assert FitterSettings.parse("free_space", "none") is None and FitterSettings.parse("segment", "false") is False
    assert FitterSettings.parse("restarts", "3") == 3 and FitterSettings.from_dict({"dim": 3}) == FitterSettings()
    assert FitterSettings(fruit="tomato").semiaxis_bounds() == FRUIT_SEMIAXES["tomato"]
    assert FitterSettings(fruit="tomato", max_semiaxis=0.2).semiaxis_bounds() == (FRUIT_SEMIAXES["tomato"][0], 0.2)

"""The classical fitter's numpy twin (`export.ransac_np`) against the torch fitter it ports.

Both are given the same minimal samples (torch's sampler is swapped for the twin's), so every fit must agree to
rounding: found, status, volume, inliers and the adaptive stop's hypothesis count, under each setting changed
from its default. Then what the twin must do on its own: known answers, seeds, errors.
"""

import inspect
import math

import numpy as np
import pytest
import torch

import greenhouse_vision.models.ransac as torch_ransac
from greenhouse_vision.export import ransac_np
from greenhouse_vision.export.ransac_np import DEFAULTS, RansacNumpy, central_components, crop_seed
from greenhouse_vision.models.ellipsoid import FIT_STATUS
from greenhouse_vision.models.ops.segment import central_components as torch_components
from greenhouse_vision.trainers.evaluation import crop_seed as torch_crop_seed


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


def _shared_samples(monkeypatch):
    """Torch's sampler replaced by the twin's (each cloud from its own seed), so both fit the same samples."""

    def sampler(mask, count, size, generator=None, seeds=None):
        assert size == 9 and seeds is not None and len(seeds) == mask.shape[0]
        rows = [ransac_np._default_sampler(m.numpy(), count, int(s)) for m, s in zip(mask, seeds)]
        return torch.from_numpy(np.stack(rows))

    monkeypatch.setattr(torch_ransac, "sample_subsets", sampler)


def test_defaults_are_the_torch_fitters():
    signature = inspect.signature(torch_ransac.RansacEllipsoid.__init__).parameters
    assert {k: p.default for k, p in signature.items() if k != "self"} == DEFAULTS
    assert ransac_np.FRUIT_SEMIAXES == torch_ransac.FRUIT_SEMIAXES
    assert ransac_np.RESTART_STRIDE == torch_ransac.RESTART_STRIDE
    assert ransac_np.FIT_STATUS == FIT_STATUS
    assert (ransac_np.EXPLAINED_WITHIN, ransac_np.RESCALE_FLOOR) == (
        torch_ransac.EXPLAINED_WITHIN,
        torch_ransac.RESCALE_FLOOR,
    )
    crop = type("C", (), {"points": np.arange(30.0).reshape(10, 3)})()
    assert crop_seed(crop.points, 4) == torch_crop_seed(crop, 4) and crop_seed(crop.points) == torch_crop_seed(crop)


def test_the_final_size_check_is_the_torch_fitters():
    semiaxes = np.array(
        [
            [0.05, 0.04, 0.02],
            [0.05, 0.04, 0.012],
            [0.061, 0.04, 0.03],
            [0.045, 0.02, 0.0152],
            [0.03, 0.02, 0.99 * 0.015],
            [0.03, 0.02, 0.012],
            [0.05, 0.03, np.nan],
        ]
    )
    answers = []
    for settings in ({"fruit": None, "max_axis_ratio": 3.0, "min_semiaxis": 0.015, "max_semiaxis": 0.06}, {}):
        twin, torch_fitter = RansacNumpy(**settings), torch_ransac.RansacEllipsoid(**settings)
        expected = torch_fitter._plausible(torch.from_numpy(semiaxes)).tolist()
        assert [twin._plausible(row) for row in semiaxes] == expected
        answers += expected
    assert answers[:7] == [True, False, False, True, True, False, False]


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
def test_same_samples_same_fit_as_torch(settings, crops, monkeypatch):
    _shared_samples(monkeypatch)
    torch_fitter, numpy_fitter = torch_ransac.RansacEllipsoid(**settings), RansacNumpy(**settings)
    found = 0
    for seed, crop in enumerate(crops):
        expected = torch_fitter(torch.from_numpy(crop)[None], seeds=torch.tensor([seed]))
        got = numpy_fitter.fit(crop, seed)
        assert got.found == bool(expected.found[0]) and got.status == int(expected.status[0]), seed
        assert got.num_hypotheses == int(expected.num_hypotheses[0]), seed
        assert got.num_valid_hypotheses == int(expected.num_valid_hypotheses[0]), seed
        assert np.array_equal(got.inliers, expected.inliers[0].numpy()), seed
        if got.found:
            found += 1
            assert got.volume == pytest.approx(float(expected.volume[0]), rel=1e-9)
            assert got.center == pytest.approx(expected.center[0].numpy(), abs=1e-9)
            assert got.semiaxes == pytest.approx(expected.semiaxes[0].numpy(), rel=1e-9)
            # the axes up to their signs: the same shape matrix
            shape = (got.rotation / got.semiaxes**2) @ got.rotation.T
            rotation, semiaxes = expected.rotation[0].numpy(), expected.semiaxes[0].numpy()
            assert shape == pytest.approx((rotation / semiaxes**2) @ rotation.T, rel=1e-7, abs=1e-3)
        else:
            assert math.isnan(got.volume) and not got.inliers.any() and got.reason
    assert found >= 3  # the comparison saw real fits, not only failures


def test_segmentation_is_the_torch_segmentation(crops):
    for crop in crops[2:5]:  # the large crop (subset path) and the cluttered ones
        mask = np.isfinite(crop).all(1)
        expected = torch_components(torch.from_numpy(crop)[None], torch.from_numpy(mask)[None], candidates=3)[0]
        assert np.array_equal(central_components(crop, mask, candidates=3), expected.numpy())
    with_nan = crops[3].copy()
    with_nan[::7] = np.nan
    expected = torch_components(torch.from_numpy(with_nan)[None], candidates=2)[0]
    assert np.array_equal(central_components(with_nan, candidates=2), expected.numpy())
    # the board's ring around the fruit's shadow: ranked by central points, not size, in both
    ring = np.concatenate([crops[0], _ring(1000, 0.04, 0.09) + [0, 0, 0.1] + crops[0].mean(0)])
    expected = torch_components(torch.from_numpy(ring)[None], candidates=3)[0].numpy()
    assert np.array_equal(central_components(ring, candidates=3), expected)
    assert expected[0, : len(crops[0])].mean() > 0.9 and not expected[0, len(crops[0]) :].any()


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
    fit = RansacNumpy(roundness=None).fit(crop, seed=3)
    assert fit.found and fit.reason is None
    assert fit.volume == pytest.approx(4 / 3 * math.pi * np.prod(semiaxes), rel=0.05)
    assert fit.semiaxes == pytest.approx(sorted(semiaxes, reverse=True), rel=0.08)
    assert fit.center == pytest.approx([0.0, 0.0, 0.7], abs=0.004)
    # the outliers (the first 15 %) are not inliers; most of the surface is
    assert fit.inliers[:60].mean() < 0.3 and fit.inliers[60:].mean() > 0.8
    # the adaptive stop: a clean crop needs far fewer than the 1000 hypotheses
    clean = RansacNumpy().fit(_surface(rng, 400, noise=0.0003), seed=1)
    assert clean.found and clean.num_hypotheses < 200
    # the same crop and seed give the same fit; fit_many seeds each crop by its own points
    again = RansacNumpy(roundness=None).fit(crop, seed=3)
    assert again.volume == fit.volume and np.array_equal(again.inliers, fit.inliers)
    alone = RansacNumpy().fit_many([crop])[0]
    beside = RansacNumpy().fit_many([clean_crop := _surface(rng, 300), crop])[1]
    assert alone.volume == beside.volume and len(clean_crop) == 300
    # fit_many mixes its seed with each crop's checksum
    reseeded = RansacNumpy().fit_many([crop], seed=1)[0]
    assert reseeded.volume == RansacNumpy().fit(crop, crop_seed(crop, 1)).volume != alone.volume
    # the repr names what differs from the defaults (the fruit's bounds are derived, not settings)
    assert repr(RansacNumpy()) == "RansacNumpy()"
    assert repr(RansacNumpy(fruit="tomato", threshold=0.002)) == "RansacNumpy(threshold=0.002, fruit='tomato')"
    assert RansacNumpy(fruit="tomato").min_semiaxis == ransac_np.FRUIT_SEMIAXES["tomato"][0]


def test_chunking_does_not_change_the_fit():
    rng = np.random.default_rng(7)
    crop = _surface(rng, 300, noise=0.001, outliers=0.1)
    whole = RansacNumpy(confidence=None, num_hypotheses=300).fit(crop, seed=2)
    for chunk_elements in (300 * 37, 300 * 64 + 1):  # uneven chunks of 37 and 64 hypotheses
        chunked = RansacNumpy(confidence=None, num_hypotheses=300, chunk_elements=chunk_elements).fit(crop, seed=2)
        assert chunked.volume == whole.volume and np.array_equal(chunked.inliers, whole.inliers)


def test_failures_say_why():
    rng = np.random.default_rng(2)
    few = RansacNumpy().fit(_surface(rng, 6))
    assert not few.found and few.status == ransac_np.STATUS_TOO_FEW and few.reason == "too few valid points"
    # as the torch fitter counts it: every hypothesis drawn (none of them valid), nothing dropped or inlying
    assert (few.num_hypotheses, few.num_valid_hypotheses, few.num_dropped_points, few.num_inliers) == (1000, 0, 0, 0)
    flat = np.column_stack([rng.uniform(-0.05, 0.05, (200, 2)), np.full(200, 0.8)])
    board = RansacNumpy().fit(flat)
    assert not board.found and board.status == ransac_np.STATUS_NO_ELLIPSOID
    nan_rows = _surface(rng, 200)
    nan_rows[:5] = np.nan
    assert RansacNumpy().fit(nan_rows).num_dropped_points == 5
    with pytest.raises(ValueError, match="unknown RANSAC settings \\['thresold'\\]"):
        RansacNumpy(thresold=0.002)
    with pytest.raises(ValueError, match="shape \\(N, 3\\)"):
        RansacNumpy().fit(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="fruit must be one of"):
        RansacNumpy(fruit="melon")
    with pytest.raises(ValueError, match="ellipsoids only"):
        RansacNumpy(dim=2)
    for bad in (0.5, float("inf"), True):  # as the torch fitter: a number ≥ 1, not a bool
        with pytest.raises(ValueError, match="rescale_window must be a number ≥ 1"):
            RansacNumpy(rescale_window=bad)
    with pytest.raises(ValueError, match="restarts must be a positive integer"):
        RansacNumpy(restarts=True)


def test_when_the_central_component_gives_no_fit_it_is_tried_looser_first(monkeypatch):
    """As the torch fitter: the central component once more at relaxed_axis_ratio before the next component."""
    crop = _cluttered(np.random.default_rng(5))
    calls, real_fit = [], RansacNumpy._fit

    def strict_fails_on_the_first(self, points, mask, seed, window=None):
        fit = real_fit(self, points, mask, seed, window)
        first = bool(mask[:260].mean() > 0.9)  # the fruit's points come first in the crop
        calls.append(("fruit" if first else "other", self.max_axis_ratio, self.filters[0]))
        if first and self.max_axis_ratio == 2.0:
            fit.found, fit.status = False, ransac_np.STATUS_NO_ELLIPSOID
        return fit

    monkeypatch.setattr(RansacNumpy, "_fit", strict_fails_on_the_first)
    fit = RansacNumpy().fit(crop, seed=1)
    assert calls == [("fruit", 2.0, 2.0), ("fruit", 2.5, 2.5)] and fit.found
    assert fit.volume == pytest.approx(4 / 3 * math.pi * 0.035 * 0.03 * 0.028, rel=0.15)
    calls.clear()
    RansacNumpy(relaxed_axis_ratio=None).fit(crop, seed=1)
    assert calls[0] == ("fruit", 2.0, 2.0) and calls[1][0] == "other" and {c[1] for c in calls} == {2.0}


def test_the_extent_bounds_pieces_are_the_torch_fitters(crops):
    """The crop's angular window and a fit's silhouette widths, twin against torch, and known widths."""
    from types import SimpleNamespace

    from greenhouse_vision.models.ops.hypotheses import crop_window as torch_window

    for crop in [*crops[:5], crops[0] - np.array([0.0, 0.0, 0.7])]:  # the last in an object-centred frame
        finite = np.isfinite(crop).all(1)
        expected = torch_window(torch.from_numpy(crop)[None], torch.from_numpy(finite)[None])[0].numpy()
        assert np.array_equal(ransac_np.crop_window(crop, finite), expected)
    assert np.isinf(ransac_np.crop_window(crops[0] - np.array([0.0, 0.0, 0.7]), np.ones(len(crops[0]), bool))).all()
    # an ellipsoid 2 m away, semi-axes 40 / 30 / 20 mm along z / x / y (the rotation's columns; not symmetric, so a
    # transposed rotation would show): 2 · 30 mm / 2 m = 0.03 wide, 2 · 20 mm / 2 m = 0.02 tall
    rotation = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    center, semiaxes = np.array([0.1, 0.0, 2.0]), np.array([0.04, 0.03, 0.02])
    assert ransac_np.silhouette_widths(center, semiaxes, rotation) == pytest.approx([0.03, 0.02])
    fit = SimpleNamespace(
        center=torch.from_numpy(center)[None], semiaxes=torch.from_numpy(semiaxes)[None],
        rotation=torch.from_numpy(rotation)[None],
    )  # fmt: skip
    assert torch_ransac.silhouette_widths(fit)[0].numpy() == pytest.approx([0.03, 0.02])
    behind = SimpleNamespace(center=-fit.center, semiaxes=fit.semiaxes, rotation=fit.rotation)
    assert torch.isinf(torch_ransac.silhouette_widths(behind)).all()
    assert np.isinf(ransac_np.silhouette_widths(-center, semiaxes, rotation)).all()


def test_the_roundness_prior_starts_from_the_fit_the_refinement_kept(crops, monkeypatch):
    """`RansacEllipsoid`'s rule in the twin: a refinement the filters reject leaves the unrefined fit, and the prior
    starts from that one (the same fits as without the refinement)."""
    expected = [RansacNumpy(geometric=False).fit(crop, seed) for seed, crop in enumerate(crops)]

    def rejected(points, design, start, scale_sq, iterations=6):  # a 30× longer first axis: no plausible fruit
        wrong = -start / start[-1]
        wrong[0] = wrong[0] / 900
        return wrong, True

    monkeypatch.setattr(ransac_np, "geometric_refine", rejected)
    got = [RansacNumpy().fit(crop, seed) for seed, crop in enumerate(crops)]
    assert any(f.found for f in expected)
    for a, b in zip(got, expected):
        assert a.found == b.found and (not a.found or a.volume == pytest.approx(b.volume, rel=1e-9))

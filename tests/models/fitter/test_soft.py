import numpy as np
import pytest
import torch

from greenhouse_vision.datasets import collate_crops
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.models.ellipsoid import prepare_points
from greenhouse_vision.models.fitter.algebra import sample_subsets
from greenhouse_vision.models.fitter.soft import SoftRansacNumpy
from greenhouse_vision.models.ops import sample_subsets as sample_subsets_torch
from greenhouse_vision.models.soft_ransac import SoftRansacEllipsoid


def test_numpy_fitter_matches_torch_on_the_same_samples():
    # partial views and cluttered crops (some without any valid fruit-sized ellipsoid), uneven point weights and
    # per-cloud thresholds: every statistic the hybrid's correction reads must agree
    crops = [generate_crop(named_set(name), 0, i) for name in ("noisy_segment", "realsense_clutter") for i in range(6)]
    batch = collate_crops(crops, dtype=torch.float64)
    generator = torch.Generator().manual_seed(5)
    weights = torch.rand(batch["mask"].shape, generator=generator, dtype=torch.float64) + 0.1
    threshold = 5e-4 + 2e-3 * torch.rand(12, generator=generator, dtype=torch.float64)
    model = SoftRansacEllipsoid(num_hypotheses=96, threshold=5e-4, min_semiaxis=0.015, max_semiaxis=0.06)
    fit = model(
        batch["points"], batch["mask"], generator=torch.Generator().manual_seed(3), weights=weights, threshold=threshold
    )
    mask = prepare_points(batch["points"], batch["mask"], 3, 9).mask
    subsets = sample_subsets_torch(mask, 96, 9, torch.Generator().manual_seed(3)).numpy()
    got = SoftRansacNumpy(model.settings()).fit(
        batch["points"].numpy(), batch["mask"].numpy(), weights.numpy(), threshold.numpy(), subsets=subsets
    )
    assert got.found.tolist() == fit.found.tolist() and 0 < got.found.sum() < 12
    np.testing.assert_allclose(got.volume * 1e6, fit.volume.numpy() * 1e6, rtol=0, atol=1e-8)
    np.testing.assert_allclose(got.volume_std * 1e6, fit.volume_std.numpy() * 1e6, rtol=0, atol=1e-8)
    np.testing.assert_allclose(got.semiaxes, fit.semiaxes.numpy(), rtol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(got.num_inliers, fit.num_inliers.numpy())


# every setting of SoftRansacEllipsoid.settings() moved off its default once (num_hypotheses is the subsets' width)
SETTING_CHANGES = {
    "threshold": 0.001,
    "alpha": 30.0,
    "beta": 4000.0,
    "refit_top": 0,
    "refit_iterations": 1,
    "max_axis_ratio": 1.5,
    "max_axis_factor": 2.0,
    "min_semiaxis": 0.02,
    "max_semiaxis": 0.04,
}


def test_every_setting_is_ported():
    assert set(SETTING_CHANGES) | {"num_hypotheses"} == set(SoftRansacEllipsoid().settings())


@pytest.mark.parametrize("name", sorted(SETTING_CHANGES))
def test_numpy_fitter_matches_torch_at_each_setting(name):
    crops = [generate_crop(named_set(n), 1, i) for n in ("noisy_segment", "realsense_segment") for i in range(4)]
    batch = collate_crops(crops, dtype=torch.float64)
    settings = {"num_hypotheses": 48, "threshold": 5e-4, name: SETTING_CHANGES[name]}
    model = SoftRansacEllipsoid(**settings)
    assert model.settings()[name] == SETTING_CHANGES[name]
    fit = model(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(2))
    mask = prepare_points(batch["points"], batch["mask"], 3, 9).mask
    subsets = sample_subsets_torch(mask, 48, 9, torch.Generator().manual_seed(2)).numpy()
    ones = batch["mask"].double().numpy()
    got = SoftRansacNumpy(model.settings()).fit(
        batch["points"].numpy(), batch["mask"].numpy(), ones, np.full(8, model.threshold), subsets=subsets
    )
    assert got.found.tolist() == fit.found.tolist()
    np.testing.assert_allclose(got.volume * 1e6, fit.volume.numpy() * 1e6, rtol=0, atol=1e-8)
    np.testing.assert_allclose(got.volume_std * 1e6, fit.volume_std.numpy() * 1e6, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(got.num_inliers, fit.num_inliers.numpy())


def test_numpy_subsets_are_distinct_valid_points():
    mask = np.zeros((3, 40), dtype=bool)
    mask[0, :40], mask[1, 5:17], mask[2, :9] = True, True, True
    subsets = sample_subsets(mask, 200, np.random.default_rng(0))
    assert subsets.shape == (3, 200, 9)
    for b in range(3):
        assert mask[b][subsets[b]].all()
        assert all(len(set(row)) == 9 for row in subsets[b].tolist())
    assert sorted(set(subsets[2].ravel().tolist())) == list(range(9))


def test_numpy_fitter_rejects_zero_weights():
    points = np.random.default_rng(0).normal(size=(1, 20, 3))
    fitter = SoftRansacNumpy(SoftRansacEllipsoid().settings())
    with pytest.raises(ValueError, match="weights sum to 0"):
        fitter.fit(points, np.ones((1, 20), bool), np.zeros((1, 20)), np.array([0.002]), np.random.default_rng(0))


def test_numpy_eigenvalue_range_of_spheres_and_ellipsoids():
    import warnings

    from greenhouse_vision.models.fitter.algebra import eigenvalue_range as _eigenvalue_range_from_invariants
    from greenhouse_vision.models.fitter.algebra import invariants as _invariants
    from greenhouse_vision.models.ops.quadric import shape_eigenvalue_range

    rng = np.random.default_rng(0)
    coefficients = np.concatenate([rng.normal(size=(5, 10)), np.zeros((2, 10))])
    coefficients[5:, :3] = [[4.0] * 3, [1e-3] * 3]  # exact spheres: the closed form's 0/0
    coefficients[5:, -1] = -1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning for the spheres' 0/0
        trace, minors, det, _ = _invariants(coefficients)
        low, high = _eigenvalue_range_from_invariants(trace, minors, det)
    want_low, want_high = shape_eigenvalue_range(torch.from_numpy(coefficients))
    np.testing.assert_allclose(low, want_low.numpy(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(high, want_high.numpy(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(low[5:], [4.0, 1e-3], rtol=1e-12)
    np.testing.assert_allclose(high[5:], [4.0, 1e-3], rtol=1e-12)

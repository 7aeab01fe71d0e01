"""The fitters' hypothesis ops against the one-hypothesis-at-a-time references of `tests.models.fitter.naive`, on
real samples: the differentiable fitter's torch ops, and where both fitters have one (the axis filter, the weighted
refit) the hard fitter's numpy op too (its others: tests/models/fitter/test_ops.py)."""

import pytest
import torch

from greenhouse_vision.models.ops import monomials
from greenhouse_vision.models.ops.hypotheses import (
    axis_filter,
    cloud_spread,
    far_design,
    inlier_mask,
    squared_residuals,
    weighted_refit,
)
from greenhouse_vision.models.ops.minimal import solve_minimal, solve_minimal_naive
from tests.models.fitter import batched
from tests.models.fitter.naive import axis_filter_naive, squared_residuals_naive, weighted_refit_naive

IMPLEMENTATIONS = {
    "axis_filter": [axis_filter, batched.axis_filter],
    "weighted_refit": [weighted_refit, batched.weighted_refit],
    "squared_residuals": [squared_residuals, batched.squared_residuals],
    "inlier_mask": [inlier_mask, batched.inlier_mask],
}


def test_minimal_solve_matches_one_solve_per_sample(hypotheses):
    _, _, rows, coefficients, ok = hypotheses
    rows = rows.clone()
    rows[0, 0, 1] = rows[0, 0, 0]  # a singular sample
    coefficients, ok = solve_minimal(rows)
    expected, expected_ok = solve_minimal_naive(rows)
    assert not ok[0, 0] and not expected_ok[0, 0]
    assert torch.equal(ok, expected_ok)
    torch.testing.assert_close(coefficients, expected, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("axis_filter", IMPLEMENTATIONS["axis_filter"], ids=["torch", "numpy"])
@pytest.mark.parametrize("bounds", [(None, None), (0.025, 0.035)])
def test_axis_filter_matches_eigen_decompositions(hypotheses, bounds, axis_filter):
    prepared, _, _, coefficients, ok = hypotheses
    spread = cloud_spread(prepared.normalized, prepared.mask)
    args = (coefficients, spread, prepared.scale, 2.0, 5.0, *bounds)
    fast, naive = axis_filter(*args), axis_filter_naive(*args)
    assert torch.equal(fast & ok, naive & ok)
    assert 0 < int((fast & ok).sum()) < int(ok.sum())  # the filter both keeps and drops some here


@pytest.mark.parametrize("which", [0, 1], ids=["torch", "numpy"])
@pytest.mark.parametrize("residual", ["sampson", "algebraic"])
def test_residuals_and_inliers_match_the_plain_formulas(hypotheses, residual, which):
    squared_residuals, inlier_mask = IMPLEMENTATIONS["squared_residuals"][which], IMPLEMENTATIONS["inlier_mask"][which]
    prepared, design, _, coefficients, _ = hypotheses
    plain = monomials(prepared.normalized)  # the naive one needs real points, not the far padding
    fast = squared_residuals(plain, coefficients, residual)
    torch.testing.assert_close(fast, squared_residuals_naive(plain, coefficients, residual), rtol=1e-9, atol=1e-14)
    threshold_sq = torch.full((2,), 0.02**2, dtype=torch.float64)
    inliers = inlier_mask(design, coefficients, threshold_sq, residual)
    masked = torch.where(prepared.mask.unsqueeze(-1), plain, far_design(prepared.normalized, prepared.mask))
    expected = squared_residuals_naive(masked, coefficients, residual) < 0.02**2
    assert torch.equal(inliers, expected) and int(inliers.sum(-1).max()) > 50
    assert not inliers[1, :, 100:].any()  # padding is never an inlier


@pytest.mark.parametrize("weighted_refit", IMPLEMENTATIONS["weighted_refit"], ids=["torch", "numpy"])
def test_weighted_refit_matches_least_squares(hypotheses, weighted_refit):
    prepared, design, _, coefficients, _ = hypotheses
    weights = torch.rand(2, 3, 120, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    weights = weights * prepared.mask.unsqueeze(1)
    fast, ok = weighted_refit(design, weights)
    expected, expected_ok = weighted_refit_naive(design, weights)
    assert ok.all() and expected_ok.all()
    torch.testing.assert_close(fast, expected, rtol=1e-6, atol=1e-9)


def test_far_design_and_spread_known_answers():
    normalized = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [9.0, 9.0, 9.0]]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False]])
    assert cloud_spread(normalized, mask).tolist() == [2.0]  # the padded point does not count
    assert cloud_spread(normalized, torch.zeros_like(mask)).tolist() == [0.0]
    design = far_design(normalized, mask)
    torch.testing.assert_close(design[0, :2], monomials(normalized)[0, :2])
    assert design[0, 2, 0] == 1e6 and design[0, 2, -1] == 1.0  # x² of the point moved to 1000


def _axis_aligned(semiaxes, sign=1.0):
    """``sign · (Σ x_i² / a_i² − 1)`` in DESIGN's order: an ellipsoid centred at the origin."""
    a, b, c = semiaxes
    theta = torch.tensor([1 / a**2, 1 / b**2, 1 / c**2, 0, 0, 0, 0, 0, 0, -1.0], dtype=torch.float64)
    return sign * theta


@pytest.mark.parametrize("axis_filter", IMPLEMENTATIONS["axis_filter"], ids=["torch", "numpy"])
def test_axis_filter_known_ellipsoids_either_sign(axis_filter):
    # spread 0.5, factor 5: the largest semi-axis may be 2.5; ratio 2; metric bounds at 0.01 m per unit; exact
    # spheres included (all three eigenvalues equal: the closed form's 0/0 case)
    shapes = [(0.5, 0.5, 0.5), (2.4, 2.4, 2.4), (2.6, 2.6, 2.6), (1.8, 1.0, 0.95), (2.0, 0.9, 0.9), (0.55, 0.5, 0.5)]
    expected = [True, True, False, True, False, True]
    # a big sphere written with the negative sign has a small negative normalised trace (−3/√(3 + r⁴) > −1)
    coefficients = torch.stack([_axis_aligned(s, sign) for sign in (1.0, -1.0) for s in shapes])[None]
    spread, scale = torch.tensor([0.5], dtype=torch.float64), torch.tensor([0.01], dtype=torch.float64)
    for filter_ in (axis_filter, axis_filter_naive):
        got = filter_(coefficients, spread, scale, 2.0, 5.0, None, None)
        assert got[0].tolist() == expected * 2, filter_.__name__
        # metric bounds: 0.006 m ≤ every semi-axis, the largest ≤ 0.02 m
        bounded = filter_(coefficients, spread, scale, 2.0, 5.0, 0.006, 0.02)
        assert bounded[0].tolist() == [False, False, False, True, False, False] * 2, filter_.__name__
        # another spread moves the size limit: at 1.0 the largest may be 5
        wide = filter_(coefficients, torch.tensor([1.0], dtype=torch.float64), scale, 2.0, 5.0, None, None)
        assert wide[0].tolist() == [True, True, True, True, False, True] * 2, filter_.__name__


def test_weighted_refit_with_a_ridge_is_the_closed_form():
    generator = torch.Generator().manual_seed(4)
    points = torch.randn(2, 30, 3, generator=generator, dtype=torch.float64)
    design = monomials(points)
    weights = torch.rand(2, 3, 30, generator=generator, dtype=torch.float64)
    for ridge in (0.0, 0.05):
        got, ok = weighted_refit(design, weights, ridge=ridge)
        assert ok.all() and got.shape == (2, 3, 10)
        for b in range(2):
            reduced = design[b, :, :-1]
            for candidate in range(3):
                w = weights[b, candidate]
                normal = reduced.T @ (w[:, None] * reduced)
                normal = normal + ridge * torch.trace(normal) / 9 * torch.eye(9, dtype=torch.float64)
                want = torch.linalg.solve(normal, reduced.T @ w)
                torch.testing.assert_close(got[b, candidate, :-1], want, rtol=1e-9, atol=1e-12)
                assert got[b, candidate, -1] == -1.0
    assert not torch.allclose(weighted_refit(design, weights, 0.05)[0], weighted_refit(design, weights)[0])

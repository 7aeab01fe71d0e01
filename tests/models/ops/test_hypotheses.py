"""The fitters' hypothesis ops against their one-hypothesis-at-a-time ``_naive`` twins, on real samples."""

import pytest
import torch

from greenhouse_vision.models.ellipsoid import prepare_points
from greenhouse_vision.models.ops import monomials, sample_subsets
from greenhouse_vision.models.ops.hypotheses import (
    axis_filter,
    axis_filter_naive,
    cloud_spread,
    far_design,
    inlier_mask,
    refit_weights,
    sampson_weights,
    score_hypotheses,
    score_hypotheses_naive,
    squared_residuals,
    squared_residuals_naive,
    weighted_refit,
    weighted_refit_naive,
)
from greenhouse_vision.models.ops.minimal import solve_minimal, solve_minimal_naive
from tests.conftest import random_ellipsoids, surface_points


@pytest.fixture(scope="module")
def hypotheses():
    """Two noisy partial views with 15 % outliers, normalised, and 64 minimal-sample hypotheses each."""
    generator = torch.Generator().manual_seed(3)
    center, semiaxes, rotation = random_ellipsoids(2, 3, generator)
    points = surface_points(center, semiaxes, rotation, 120, generator, cap=0.2)
    points = points + 5e-4 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    points[:, :18] = center.unsqueeze(1) + 0.06 * torch.randn(2, 18, 3, generator=generator, dtype=points.dtype)
    mask = torch.ones(2, 120, dtype=torch.bool)
    mask[1, 100:] = False
    prepared = prepare_points(points, mask, 3, 9)
    design = far_design(prepared.normalized, prepared.mask)
    subsets = sample_subsets(prepared.mask, 64, 9, generator)
    rows = design.gather(1, subsets.reshape(2, -1, 1).expand(-1, -1, 10)).view(2, 64, 9, 10)
    coefficients, ok = solve_minimal(rows)
    return prepared, design, rows, coefficients, ok


def test_minimal_solve_matches_one_solve_per_sample(hypotheses):
    _, _, rows, coefficients, ok = hypotheses
    rows = rows.clone()
    rows[0, 0, 1] = rows[0, 0, 0]  # a singular sample
    coefficients, ok = solve_minimal(rows)
    expected, expected_ok = solve_minimal_naive(rows)
    assert not ok[0, 0] and not expected_ok[0, 0]
    assert torch.equal(ok, expected_ok)
    torch.testing.assert_close(coefficients, expected, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("bounds", [(None, None), (0.025, 0.035)])
def test_axis_filter_matches_eigen_decompositions(hypotheses, bounds):
    prepared, _, _, coefficients, ok = hypotheses
    spread = cloud_spread(prepared.normalized, prepared.mask)
    args = (coefficients, spread, prepared.scale, 2.0, 5.0, *bounds)
    fast, naive = axis_filter(*args), axis_filter_naive(*args)
    assert torch.equal(fast & ok, naive & ok)
    assert 0 < int((fast & ok).sum()) < int(ok.sum())  # the filter both keeps and drops some here


@pytest.mark.parametrize("residual", ["sampson", "algebraic"])
def test_residuals_and_scores_match_the_plain_formulas(hypotheses, residual):
    prepared, design, _, coefficients, _ = hypotheses
    plain = monomials(prepared.normalized)  # the naive one needs real points, not the far padding
    fast = squared_residuals(plain, coefficients, residual)
    torch.testing.assert_close(fast, squared_residuals_naive(plain, coefficients, residual), rtol=1e-9, atol=1e-14)
    threshold_sq = torch.full((2,), 0.02**2, dtype=torch.float64)
    key, count = score_hypotheses(design, coefficients, threshold_sq, residual)
    masked = torch.where(prepared.mask.unsqueeze(-1), plain, far_design(prepared.normalized, prepared.mask))
    expected_key, expected_count = score_hypotheses_naive(masked, coefficients, threshold_sq, residual)
    assert torch.equal(count, expected_count) and int(count.max()) > 50
    torch.testing.assert_close(key, expected_key, rtol=0, atol=1e-9)
    inliers = inlier_mask(design, coefficients, threshold_sq, residual)
    assert torch.equal(inliers.sum(-1), count) and not inliers[1, :, 100:].any()  # padding is never an inlier


@pytest.mark.parametrize("residual", ["sampson", "algebraic"])
def test_marginal_score_matches_the_plain_formula(hypotheses, residual):
    prepared, design, _, coefficients, _ = hypotheses
    plain = monomials(prepared.normalized)
    threshold_sq = torch.full((2,), 0.02**2, dtype=torch.float64)
    key, count = score_hypotheses(design, coefficients, threshold_sq, residual, marginal=True)
    masked = torch.where(prepared.mask.unsqueeze(-1), plain, far_design(prepared.normalized, prepared.mask))
    expected_key, expected_count = score_hypotheses_naive(masked, coefficients, threshold_sq, residual, marginal=True)
    assert torch.equal(count, expected_count)  # the inlier count at τ, for the adaptive stop
    torch.testing.assert_close(key, expected_key, rtol=1e-9, atol=1e-9)
    classic, _ = score_hypotheses(design, coefficients, threshold_sq, residual)
    assert (key <= classic + 1e-9).all() and not torch.equal(key.argsort(), classic.argsort())


def test_marginal_score_known_answer():
    """Points of the unit sphere x² + y² + z² = 1 moved off it radially: Sampson distance ≈ |r| for small r."""
    raw = torch.randn(1, 6, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    directions = torch.nn.functional.normalize(raw, dim=-1)
    offsets = torch.tensor([0.0, 0.0, 0.005, 0.01, 0.05, 0.3], dtype=torch.float64).view(1, -1, 1)  # 2 beyond τ
    design = monomials(directions * (1 + offsets))
    sphere = torch.tensor([[[1.0, 1, 1, 0, 0, 0, 0, 0, 0, -1]]], dtype=torch.float64)
    tau_sq = torch.tensor([0.02**2], dtype=torch.float64)
    key, count = score_hypotheses(design, sphere, tau_sq, "sampson", marginal=True)
    # Sampson distance of the sphere at radius ρ: (ρ² − 1) / (2ρ)
    rho = 1 + offsets.flatten()[:4]
    u = ((rho**2 - 1) / (2 * rho)) / 0.02
    assert count.item() == 4 and key.item() == pytest.approx(float(((1 - u) ** 2).sum()), rel=1e-9)


@pytest.mark.parametrize("residual", ["sampson", "algebraic"])
def test_refit_weights_are_sampson_weights_of_the_inliers(hypotheses, residual):
    prepared, design, _, coefficients, _ = hypotheses
    threshold_sq = torch.full((2,), 0.02**2, dtype=torch.float64)
    hard = refit_weights(design, coefficients[:, :4], threshold_sq, residual, marginal=False)
    inliers = inlier_mask(design, coefficients[:, :4], threshold_sq, residual)
    torch.testing.assert_close(hard, sampson_weights(design, coefficients[:, :4], inliers), rtol=1e-12, atol=0)
    soft = refit_weights(design, coefficients[:, :4], threshold_sq, residual, marginal=True)
    share = 1 - (squared_residuals(design, coefficients[:, :4], residual) / 0.02**2).clamp_max(1).sqrt()
    torch.testing.assert_close(soft, sampson_weights(design, coefficients[:, :4], share), rtol=1e-12, atol=0)
    assert torch.equal(soft > 0, inliers)


def test_weighted_refit_matches_least_squares(hypotheses):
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

"""The hard fitter's numpy ops (`models.fitter`) against the one-hypothesis-at-a-time references of
`tests.models.fitter.naive`, on real samples: each op through `tests.models.fitter.batched`, which calls it per
crop."""

import math

import pytest
import torch

from greenhouse_vision.models.ellipsoid import prepare_points
from greenhouse_vision.models.ops import (
    ellipsoid_to_quadric,
    gradient_norm_quadric,
    monomials,
    quadric_volume,
)
from greenhouse_vision.models.ops.hypotheses import far_design
from tests.conftest import random_ellipsoids, surface_points
from tests.models.fitter.batched import (
    crop_window,
    extent_filter,
    geometric_refine,
    inlier_mask,
    refit_weights,
    roundness_shrink,
    scale_along,
    score_hypotheses,
    squared_residuals,
)
from tests.models.fitter.naive import (
    RayNoise,
    extent_filter_naive,
    sampson_weights,
    score_hypotheses_naive,
    squared_residuals_naive,
)


@pytest.mark.parametrize("factor", [1.0, 1.6])
def test_extent_filter_matches_eigen_decompositions(hypotheses, factor):
    prepared, _, _, coefficients, ok = hypotheses
    window = torch.tensor([[0.05, 0.04], [0.06, 0.07]], dtype=torch.float64)
    fast = extent_filter(coefficients, prepared.centroid, prepared.scale, window, factor)
    naive = extent_filter_naive(coefficients, prepared.centroid, prepared.scale, window, factor)
    assert torch.equal(fast & ok, naive & ok)
    assert 0 < int((fast & ok).sum()) < int(ok.sum())  # it both keeps and drops some here
    # a crop not in a camera frame (inf window) bounds nothing
    open_window = torch.tensor([[0.05, 0.04], [torch.inf, torch.inf]], dtype=torch.float64)
    fast = extent_filter(coefficients, prepared.centroid, prepared.scale, open_window, factor)
    assert fast[1].all() and torch.equal(fast[0], extent_filter_naive(coefficients, prepared.centroid,
        prepared.scale, open_window, factor)[0])  # fmt: skip


def test_extent_filter_known_widths():
    """A sphere of radius r centred at depth z is 2r/z wide and tall; any scaling or sign of its coefficients and
    any normalisation give the same answer."""
    from greenhouse_vision.models.ops.quadric import ellipsoid_to_quadric

    center = torch.tensor([[0.1, -0.05, 1.0]], dtype=torch.float64)
    quadric = ellipsoid_to_quadric(center, torch.full((1, 3), 0.03, dtype=torch.float64), torch.eye(3)[None].double())
    centroid, scale = (
        torch.tensor([[0.09, -0.04, 0.98]], dtype=torch.float64),
        torch.tensor([0.02], dtype=torch.float64),
    )
    # the same sphere in the frame x' = (x − centroid) / scale: substitute x = centroid + scale·x'
    shift = (center - centroid) / scale
    normalised = ellipsoid_to_quadric(
        shift, torch.full((1, 3), 0.03 / 0.02, dtype=torch.float64), torch.eye(3)[None].double()
    )
    assert quadric.shape == normalised.shape
    coefficients = torch.stack([normalised, -3.0 * normalised], 1)  # (1, 2, 10): the sign and scale do not matter
    window = torch.tensor([[0.05, 0.05]], dtype=torch.float64)  # the sphere is 0.06 wide: 1.2 × the window
    assert extent_filter(coefficients, centroid, scale, window, 1.21).all()
    assert not extent_filter(coefficients, centroid, scale, window, 1.19).any()
    behind = extent_filter(coefficients, torch.tensor([[0.0, 0.0, -0.98]], dtype=torch.float64), scale, window, 9.0)
    assert not behind.any()  # a centre behind the camera has no silhouette to bound


def test_crop_window_is_the_angular_range_and_inf_off_camera():
    xs = torch.linspace(-0.05, 0.05, 101, dtype=torch.float64)
    grid = torch.cartesian_prod(xs, xs * 0.5)  # x/z in ±0.05, y/z in ±0.025 at z = 2
    points = torch.cat([2 * grid, torch.full((len(grid), 1), 2.0, dtype=torch.float64)], -1)[None]
    mask = torch.ones(points.shape[:2], dtype=torch.bool)
    window = crop_window(points, mask)
    torch.testing.assert_close(window, torch.tensor([[0.098, 0.049]], dtype=torch.float64))  # the 1–99 % range
    centred = points - torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)  # an object-centred frame: z ≈ 0
    assert torch.isinf(crop_window(centred, mask)).all()
    assert torch.isinf(crop_window(points, torch.zeros_like(mask))).all()  # no valid point
    with_nan = points.clone()
    with_nan[0, ::3] = torch.nan  # non-finite points are ignored, not propagated
    assert torch.isfinite(crop_window(with_nan, mask)).all()


@pytest.mark.parametrize("residual", ["sampson", "algebraic"])
def test_scores_match_the_plain_formula(hypotheses, residual):
    """(the residuals and inliers of both fitters: tests/models/ops/test_hypotheses.py)"""
    prepared, design, _, coefficients, _ = hypotheses
    plain = monomials(prepared.normalized)  # the naive one needs real points, not the far padding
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


def test_sampson_weights_are_floored_where_the_gradient_vanishes():
    # the unit sphere: ‖∇f‖² = 4ρ² (4 on it, 0 at its centre); clouds of 5 and 3 surface points plus the centre
    sphere = torch.tensor([[[1.0, 1, 1, 0, 0, 0, 0, 0, 0, -1]]], dtype=torch.float64).repeat(2, 1, 1)
    raw = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    directions = torch.nn.functional.normalize(raw, dim=-1)
    points = torch.cat([directions, torch.zeros(2, 1, 3, dtype=torch.float64)], dim=1)  # (2, 7, 3)
    design = monomials(points)
    inliers = torch.ones(2, 1, 7, dtype=torch.bool)
    inliers[1, 0, 3:6] = False  # the second cloud: 3 surface points and the centre
    typical = torch.tensor([4 * 6 / 7, 4 * 3 / 4], dtype=torch.float64)  # the inliers' mean ‖∇f‖²
    want = torch.where(inliers[:, 0], 1 / 4.0, 0.0).double()
    want[:, -1] = 1 / (1e-3 * typical)
    torch.testing.assert_close(sampson_weights(design, sphere, inliers)[:, 0], want, rtol=1e-9, atol=0)
    # refit_weights with the algebraic residual counts the centre (|f| / ‖θ‖ = 1/2 < τ = 1) and floors it alike
    got = refit_weights(design, sphere, torch.tensor([1.0, 1.0], dtype=torch.float64), "algebraic", marginal=False)
    everything = torch.full((2, 7), 1 / 4.0, dtype=torch.float64)
    everything[:, -1] = 1 / (1e-3 * 4 * 6 / 7)
    torch.testing.assert_close(got[:, 0], everything, rtol=1e-9, atol=0)


_ORIGIN = torch.tensor([[0.3, -0.2, -12.0], [-0.5, 0.1, -10.0]], dtype=torch.float64)


@pytest.mark.parametrize(("grazing", "lateral", "use"), [(0.0, 0.25, (True, True)), (0.4, 0.1, (True, False))])
def test_ray_noise_residuals_and_scores_match_the_plain_formulas(hypotheses, grazing, lateral, use):
    """The depth camera's residual from one product (its ray terms as quadrics) against the formula per point; a
    cloud not in use keeps the Sampson distance."""
    prepared, design, _, coefficients, _ = hypotheses
    ray = RayNoise(_ORIGIN, torch.tensor(use), grazing, lateral)
    plain = monomials(prepared.normalized)
    fast = squared_residuals(plain, coefficients, "sampson", ray=ray)
    torch.testing.assert_close(
        fast, squared_residuals_naive(plain, coefficients, "sampson", ray), rtol=1e-9, atol=1e-14
    )
    if not use[1]:
        torch.testing.assert_close(fast[1], squared_residuals(plain, coefficients, "sampson")[1], rtol=1e-12, atol=0)
    assert not torch.allclose(fast[0], squared_residuals(plain, coefficients, "sampson")[0])
    threshold_sq = torch.full((2,), 0.02**2, dtype=torch.float64)
    masked = torch.where(prepared.mask.unsqueeze(-1), plain, far_design(prepared.normalized, prepared.mask))
    for marginal in (False, True):
        key, count = score_hypotheses(design, coefficients, threshold_sq, "sampson", marginal=marginal, ray=ray)
        expected_key, expected_count = score_hypotheses_naive(
            masked, coefficients, threshold_sq, "sampson", marginal, ray
        )
        assert torch.equal(count, expected_count) and int(count.max()) > 30
        torch.testing.assert_close(key, expected_key, rtol=1e-9, atol=1e-9)
    inliers = inlier_mask(design, coefficients, threshold_sq, "sampson", ray)
    assert torch.equal(inliers.sum(-1), count) and not inliers[1, :, 100:].any()  # padding is never an inlier
    # the refit weights: each point's marginal share over the ray denominator f² / r²
    weights = refit_weights(design, coefficients[:, :4], threshold_sq, "sampson", True, ray)
    residual_sq = squared_residuals(design, coefficients[:, :4], "sampson", ray=ray)
    value_sq = (coefficients[:, :4] @ design.transpose(1, 2)).square()
    share = (1 - (residual_sq / threshold_sq.view(-1, 1, 1)).clamp_max(1).sqrt()) * residual_sq / value_sq
    rows = prepared.mask.unsqueeze(1) & (share > 0)
    torch.testing.assert_close(weights[rows], share[rows], rtol=1e-7, atol=0)  # (the 1e-3 floor is not reached)


def test_ray_noise_known_answers():
    """A sphere of radius 1 at z = 10 seen from the origin: at the apex the ray meets the skin head on (the Sampson
    distance); at the silhouette it grazes it, and a depth image's noise (g = 0) scales the residual by
    √(1 + λ²) / λ; with g = 1 the residual is the Sampson distance everywhere."""
    sphere = torch.tensor([[[1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -20.0, 99.0]]], dtype=torch.float64)
    rim = torch.tensor([0.1, 0.0, 0.99**0.5]) * 99.0**0.5  # where a ray from the origin touches the sphere
    center = torch.tensor([0.0, 0.0, 10.0])
    outside = center + 1.001 * (rim - center)  # off the skin along its normal, its ray still (nearly) tangent
    points = torch.stack([torch.tensor([0.0, 0.0, 8.99]), outside], dim=0).double()[None]
    design = monomials(points)
    sampson = squared_residuals(design, sphere, "sampson")[0, 0]
    origin, lateral = torch.zeros(1, 3, dtype=torch.float64), 0.25
    depth_image = squared_residuals(design, sphere, "sampson", ray=RayNoise(origin, torch.tensor([True]), 0.0, lateral))
    torch.testing.assert_close(depth_image[0, 0, 0], sampson[0], rtol=1e-12, atol=0)  # head on
    expected_rim = sampson[1] * (1 + lateral**2) / lateral**2  # the point's ray is tangent to the sphere
    torch.testing.assert_close(depth_image[0, 0, 1], expected_rim, rtol=1e-3, atol=0)
    flat = squared_residuals(design, sphere, "sampson", ray=RayNoise(origin, torch.tensor([True]), 1.0, lateral))
    torch.testing.assert_close(flat[0, 0], sampson, rtol=1e-12, atol=0)


def _geometric_reference_one(design, start, scale_sq):
    """`geometric_refine` of one cloud by a general optimiser: LBFGS on ``Σ r²/(r² + c²)`` of the Sampson
    distance, the constant held at −1 by the parametrisation."""
    free = (-start[:-1] / start[-1]).double().clone().requires_grad_()
    optimiser = torch.optim.LBFGS([free], max_iter=200, tolerance_grad=1e-12, line_search_fn="strong_wolfe")
    minus_one = -torch.ones(1, dtype=torch.float64)

    def closure():
        optimiser.zero_grad()
        theta = torch.cat([free, minus_one])
        r_sq = (design @ theta).square() / (design @ gradient_norm_quadric(theta.unsqueeze(0))[0])
        loss = (r_sq / (r_sq + scale_sq)).sum()
        loss.backward()
        return loss

    optimiser.step(closure)
    return torch.cat([free.detach(), minus_one])


def _geometric_reference(design, start, use, scale_sq):
    return torch.stack(
        [_geometric_reference_one(design[b][use[b]].double(), start[b], scale_sq[b]) for b in range(len(start))]
    )


def test_geometric_refinement_reaches_the_robust_sampson_minimum_and_keeps_an_exact_fit(generator):
    center, semiaxes, rotation = random_ellipsoids(3, 3, generator)
    clean = surface_points(center, semiaxes, rotation, 200, generator, cap=0.5)  # partial views, as a camera's
    noisy = clean + 0.01 * semiaxes.mean(-1, keepdim=True).unsqueeze(-1) * torch.randn(clean.shape, generator=generator)
    prepared = prepare_points(noisy, None, 3, 9)
    design = monomials(prepared.normalized.double())
    use = torch.ones(noisy.shape[:2], dtype=torch.bool)
    # start from a fit of the clean points in the noisy cloud's frame, shrunk by 5 %: not the minimum
    truth = ellipsoid_to_quadric(
        (center - prepared.centroid) / prepared.scale.unsqueeze(-1),
        0.95 * semiaxes / prepared.scale.unsqueeze(-1),
        rotation,
    )
    scale_sq = torch.full((3,), 0.02**2, dtype=torch.float64)
    refined, ok = geometric_refine(prepared.normalized, design, truth, use, scale_sq, iterations=30)
    reference = _geometric_reference(design, truth, use, scale_sq)
    assert ok.all()
    assert torch.allclose(refined, reference, rtol=1e-5, atol=1e-7)
    assert (quadric_volume(refined) / quadric_volume(truth) > 1.05).all()  # the shrunken start grows back
    # on noiseless points an exact start is a minimum (r = 0): it stays, to rounding
    exact = prepare_points(clean, None, 3, 9)
    exact_design = monomials(exact.normalized.double())
    start = ellipsoid_to_quadric(
        (center - exact.centroid) / exact.scale.unsqueeze(-1), semiaxes / exact.scale.unsqueeze(-1), rotation
    )
    kept, ok = geometric_refine(exact.normalized, exact_design, start, use, scale_sq)
    assert ok.all() and torch.allclose(kept, -start / start[:, -1:], rtol=1e-8, atol=1e-10)


def test_geometric_refinement_refuses_what_it_cannot_refine():
    points = torch.randn(2, 20, 3, dtype=torch.float64)
    design = monomials(points)
    start = torch.randn(2, 10, dtype=torch.float64)
    start[0, -1] = 0.0  # no constant to hold at −1
    use = torch.ones(2, 20, dtype=torch.bool)
    use[1, 5:] = False  # five points cannot fix nine coefficients
    refined, ok = geometric_refine(points, design, start, use, torch.ones(2, dtype=torch.float64))
    assert not ok.any() and torch.equal(refined, start)


def _view_shape(theta, view):
    """``g = log(chord / √(silhouette area / π))`` of one ellipsoid ``theta (10,)`` seen along ``view``, the long
    way: centre and shape matrix from the quadric, the chord through the centre along the view, and the area of
    the shadow's ellipse (the shape matrix projected on the plane across the view)."""
    a11, a22, a33, d, e, f, g, h, i, j = theta
    quadratic = torch.stack([torch.stack([a11, d / 2, e / 2]), torch.stack([d / 2, a22, f / 2]),
                             torch.stack([e / 2, f / 2, a33])])  # fmt: skip
    half = torch.stack([g, h, i]) / 2
    center = -torch.linalg.solve(quadratic, half)
    shape = -(j + half @ center) * torch.linalg.inv(quadratic)  # semi-axes² along its eigenvectors
    chord = 1 / torch.sqrt(view @ torch.linalg.solve(shape, view))
    across = torch.linalg.svd(torch.eye(3, dtype=theta.dtype) - torch.outer(view, view))[0][:, :2]
    area = torch.sqrt(torch.linalg.det(across.T @ shape @ across))
    return torch.log(chord) - 0.5 * torch.log(area)


def _roundness_reference(points, theta, view, prior, noise):
    """`roundness_shrink` of one cloud by autograd: Sampson residuals and their Jacobian, the weighted normal
    matrix, and the gradient of `_view_shape`."""
    theta = -theta / theta[-1]
    free = theta[:-1].clone()

    def residuals(free):
        full = torch.cat([free, theta[-1:]])
        design = monomials(points.unsqueeze(0))[0]
        return (design @ full) / (design @ gradient_norm_quadric(full.unsqueeze(0))[0]).sqrt()

    r = residuals(free)
    jac = torch.autograd.functional.jacobian(residuals, free)
    c_sq = (2 * 1.4826 * r.abs().median()).square()
    w = c_sq**2 / (r.square() + c_sq).square()
    normal = (jac * w.unsqueeze(-1)).T @ jac
    variance = (w * r.square()).sum() / (w.sum() - 9)
    grad = torch.autograd.functional.jacobian(lambda f: _view_shape(torch.cat([f, theta[-1:]]), view), free)
    spread_sq = noise**2 * variance * grad @ torch.linalg.solve(normal, grad)
    weight = prior**2 / (prior**2 + spread_sq)
    return -(1 - weight) * _view_shape(theta, view)


def test_roundness_shrink_is_the_posterior_of_the_view_shape(generator):
    center, semiaxes, rotation = random_ellipsoids(3, 3, generator)
    clean = surface_points(center, semiaxes, rotation, 300, generator, cap=0.2)  # the camera-facing part
    noisy = clean + 0.003 * torch.randn(clean.shape, generator=generator, dtype=clean.dtype)
    prepared = prepare_points(noisy, None, 3, 9)
    normalized = prepared.normalized.double()
    design = monomials(normalized)
    theta = ellipsoid_to_quadric(
        (center - prepared.centroid) / prepared.scale.unsqueeze(-1), semiaxes / prepared.scale.unsqueeze(-1), rotation
    )
    use = torch.ones(noisy.shape[:2], dtype=torch.bool)
    view = center / center.norm(dim=-1, keepdim=True)
    log_scale, ok = roundness_shrink(normalized, design, theta, use, view, 0.1, 4.0)
    assert ok.all()
    reference = torch.stack([_roundness_reference(normalized[b], theta[b], view[b], 0.1, 4.0) for b in range(3)])
    assert torch.allclose(log_scale, reference, rtol=1e-6, atol=1e-9)
    # only the points in ``use`` count (for σ̂, the weights and the covariance): the same answer with far points
    # appended and left out of ``use``
    far = 3 * torch.randn(3, 40, 3, generator=generator, dtype=normalized.dtype)
    padded = torch.cat([normalized, far], 1)
    inside = torch.cat([use, torch.zeros(3, 40, dtype=torch.bool)], 1)
    masked, _ = roundness_shrink(padded, monomials(padded), theta, inside, view, 0.1, 4.0)
    assert torch.allclose(masked, log_scale, rtol=1e-9, atol=1e-12)
    shapes = torch.stack([_view_shape(-theta[b] / theta[b, -1], view[b]) for b in range(3)])
    assert (log_scale * shapes < 0).all() and (log_scale.abs() < shapes.abs()).all()  # towards round, not past
    # a sure prior draws every fit to the silhouette's sphere; a vague one, or noiseless points, leave it
    sure, _ = roundness_shrink(normalized, design, theta, use, view, 1e-6, 4.0)
    assert torch.allclose(sure, -shapes, atol=1e-6)
    vague, _ = roundness_shrink(normalized, design, theta, use, view, 1e3, 4.0)
    assert vague.abs().max() < 1e-6
    exact = prepare_points(clean, None, 3, 9)
    start = ellipsoid_to_quadric(
        (center - exact.centroid) / exact.scale.unsqueeze(-1), semiaxes / exact.scale.unsqueeze(-1), rotation
    )
    kept, ok = roundness_shrink(exact.normalized, monomials(exact.normalized.double()), start, use, view, 0.1, 4.0)
    assert ok.all() and kept.abs().max() < 1e-6


def test_roundness_shrink_knows_the_spheroid_and_refuses_what_it_cannot_measure():
    # an oblate spheroid (a, a, c) seen along its short axis: g = log(c / a), whatever its size
    points = torch.randn(1, 50, 3, dtype=torch.float64)
    a, c = 2.0, 1.5
    theta = torch.tensor([[1 / a**2, 1 / a**2, 1 / c**2, 0, 0, 0, 0, 0, 0, -1.0]], dtype=torch.float64)
    view = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    use = torch.ones(1, 50, dtype=torch.bool)
    sure, ok = roundness_shrink(points, monomials(points), theta, use, view, 1e-6, 1.0)
    assert ok.all() and float(sure[0]) == pytest.approx(-math.log(c / a), rel=1e-6)
    bad = theta.repeat(3, 1)
    bad[0, -1] = 0.0  # no constant
    bad[1, 2] = -1.0  # a hyperboloid, no ellipsoid
    few = use.repeat(3, 1)
    few[2, 10:] = False  # ten points cannot measure nine coefficients and a residual
    log_scale, ok = roundness_shrink(points.repeat(3, 1, 1), monomials(points).repeat(3, 1, 1), bad, few,
                                     view.repeat(3, 1), 0.1, 4.0)  # fmt: skip
    assert not ok.any() and torch.equal(log_scale, torch.zeros(3, dtype=torch.float64))


def test_scale_along_stretches_the_depth_and_keeps_the_silhouette_and_the_near_surface(generator):
    center, semiaxes, rotation = random_ellipsoids(4, 3, generator)
    theta = ellipsoid_to_quadric(center, semiaxes, rotation)
    view = center / center.norm(dim=-1, keepdim=True)
    log_scale = torch.tensor([0.3, -0.2, 0.0, -0.5], dtype=torch.float64)
    out = scale_along(theta, view, log_scale)
    assert torch.allclose(out.norm(dim=-1), torch.ones(4, dtype=torch.float64))
    assert torch.allclose(quadric_volume(out) / quadric_volume(theta), log_scale.exp(), rtol=1e-9)
    for b in range(4):
        before, after = _view_shape(theta[b], view[b]), _view_shape(out[b], view[b])
        assert float(after - before) == pytest.approx(float(log_scale[b]), abs=1e-9)  # the depth, and only it
        # the near point of the line of sight through the centre stays on the surface, and stays the nearest
        shape = torch.linalg.inv(rotation[b] @ torch.diag(semiaxes[b] ** -2) @ rotation[b].T)
        chord = 1 / torch.sqrt(view[b] @ torch.linalg.solve(shape, view[b]))
        near = center[b] - chord * view[b]
        design = monomials(near.view(1, 1, 3))[0]
        assert float(design @ out[b]) == pytest.approx(0.0, abs=1e-12)
    # a sphere of radius r, 1 m away along z, stretched by 1.5: semi-axes (r, r, 1.5 r), its front where it was
    r = 0.03
    sphere = ellipsoid_to_quadric(torch.tensor([[0.0, 0.0, 1.0]]).double(), torch.full((1, 3), r).double(),
                                  torch.eye(3).double().unsqueeze(0))  # fmt: skip
    along_z = torch.tensor([[0.0, 0.0, 1.0]]).double()
    stretched = scale_along(sphere, along_z, torch.tensor([math.log(1.5)]).double())
    front = torch.tensor([[0.0, 0.0, 1.0 - r + 1.5 * r]]).double()
    expected = ellipsoid_to_quadric(front, torch.tensor([[r, r, 1.5 * r]]).double(), torch.eye(3).double().unsqueeze(0))
    assert torch.allclose(stretched, expected / expected.norm(dim=-1, keepdim=True), atol=1e-9)

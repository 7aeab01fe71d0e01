import math

import numpy as np
import pytest
import torch

from greenhouse_vision.datasets import collate_crops
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.models import build_model
from greenhouse_vision.models.fitter import DEFAULTS
from greenhouse_vision.models.ops import sample_subsets
from greenhouse_vision.models.ops.soft_score import soft_inlier_scores
from greenhouse_vision.models.soft_ransac import SoftRansacEllipsoid
from tests.conftest import random_ellipsoids, surface_points
from tests.models.fitter.naive import ransac_naive


@pytest.fixture(scope="module")
def noisy():
    crops = [generate_crop(named_set("noisy_segment"), 0, i) for i in range(12)]
    batch = collate_crops(crops, dtype=torch.float64)
    return batch, torch.tensor([c.volume for c in crops], dtype=torch.float64)


def test_high_alpha_picks_what_the_hard_fitter_picks(noisy):
    """At a high α the soft fitter is the thesis's hard fitter (the literal loop of `ransac_naive`) on its own
    minimal samples."""
    batch, _ = noisy
    soft = SoftRansacEllipsoid(num_hypotheses=128, threshold=5e-4, alpha=1e4, beta=5e5, refit_top=0)
    got = soft(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(3))
    subsets = sample_subsets(batch["mask"], 128, 9, torch.Generator().manual_seed(3))  # the soft fitter's draws
    expected = []
    for b in range(len(got.volume)):
        valid = batch["points"][b][batch["mask"][b]].numpy()  # (collate_crops pads at the end)
        naive = ransac_naive(valid, subsets[b].numpy(), threshold=5e-4)
        expected.append(4 / 3 * math.pi * float(np.prod(naive["semiaxes"])))
    torch.testing.assert_close(got.volume, torch.tensor(expected, dtype=got.volume.dtype), rtol=1e-6, atol=0)
    assert got.found.all() and (got.volume_std / got.volume < 1e-3).all()
    assert torch.allclose(got.hypothesis_weights.amax(1), torch.ones(len(got.volume), dtype=torch.float64))


def test_known_answer_on_a_clean_ellipsoid(generator):
    center, semiaxes, rotation = random_ellipsoids(2, generator=generator)
    points = surface_points(center, semiaxes, rotation, 200, generator)
    fit = SoftRansacEllipsoid(num_hypotheses=32, threshold=1e-4)(points, generator=generator)
    torch.testing.assert_close(fit.volume, 4 / 3 * torch.pi * semiaxes.prod(-1), rtol=1e-6, atol=0)


def test_gradcheck_points_and_weights():
    generator = torch.Generator().manual_seed(0)
    center, semiaxes, rotation = random_ellipsoids(1, generator=generator)
    points = surface_points(center, semiaxes, rotation, 14, generator)
    points = points + 1e-3 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    weights = torch.rand(1, 14, generator=generator, dtype=torch.float64) + 0.5
    model = SoftRansacEllipsoid(num_hypotheses=6, threshold=0.01, alpha=5.0, refit_top=2)

    def volume(p, w):
        return model(p, weights=w, generator=torch.Generator().manual_seed(1)).volume

    assert torch.autograd.gradcheck(volume, (points.requires_grad_(), weights.requires_grad_()), eps=1e-7, atol=1e-5)


def test_gradients_reach_sampling_logits(noisy):
    batch, truth = noisy
    for sampling in ("gumbel", "reinforce"):
        logits = torch.zeros(batch["mask"].shape, dtype=torch.float64, requires_grad=True)
        model = SoftRansacEllipsoid(num_hypotheses=64, threshold=5e-4, sampling=sampling)
        fit = model(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(0), logits=logits)
        loss = ((fit.volume - truth).abs() / truth).mean()
        if sampling == "reinforce":
            loss = loss + (loss.detach() * fit.log_prob).mean()  # REINFORCE term (no baseline here)
        loss.backward()
        assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0, sampling


def test_soft_score_is_monotone_in_the_threshold():
    distance = torch.rand(2, 5, 40, dtype=torch.float64)
    weights = torch.ones(2, 40, dtype=torch.float64)
    scores = [
        soft_inlier_scores(distance, torch.full((2,), tau), torch.full((2,), 5 / tau), weights)
        for tau in (0.05, 0.1, 0.2, 0.4)
    ]
    for low, high in zip(scores, scores[1:]):
        assert (high > low).all()


def test_degenerate_clouds_have_no_nan_gradients():
    points = torch.zeros(3, 20, 3, dtype=torch.float64)
    points[0] = torch.randn(20, 3, dtype=torch.float64) * torch.tensor([0.03, 0.03, 0.0])  # a plane
    points[1, :, 0] = torch.linspace(0, 0.05, 20, dtype=torch.float64)  # a line
    points[2] = torch.randn(20, 3, dtype=torch.float64) * 0.03  # a blob: may fit
    mask = torch.ones(3, 20, dtype=torch.bool)
    mask[1, 5:] = False  # and too few points
    points.requires_grad_()
    fit = SoftRansacEllipsoid(num_hypotheses=32, threshold=0.002)(
        points, mask, generator=torch.Generator().manual_seed(0)
    )
    assert not fit.found[:2].any() and (fit.volume[:2] == 0).all() and (fit.volume_std[:2] == 0).all()
    (fit.volume * fit.found).sum().backward()
    assert torch.isfinite(points.grad).all()


def test_bad_arguments(noisy):
    batch, _ = noisy
    for kwargs, message in [
        ({"threshold": 0.0}, "threshold must be a positive"),
        ({"alpha": -1.0}, "alpha must be a positive"),
        ({"beta": 0.0}, "beta must be a positive"),
        ({"sampling": "magic"}, "valid samplings"),
    ]:
        with pytest.raises(ValueError, match=message):
            SoftRansacEllipsoid(**kwargs)
    model = SoftRansacEllipsoid(num_hypotheses=8)
    weights = torch.ones(batch["mask"].shape, dtype=torch.float64)
    weights[2] = 0
    with pytest.raises(ValueError, match=r"point weights sum to 0 in clouds \[2\]"):
        model(batch["points"], batch["mask"], weights=weights)
    with pytest.raises(ValueError, match="non-negative"):
        model(batch["points"], batch["mask"], weights=-weights)
    with pytest.raises(ValueError, match="gumbel sampling needs logits"):
        SoftRansacEllipsoid(sampling="gumbel")(batch["points"], batch["mask"])


def test_registered_as_a_fitter(noisy):
    batch, truth = noisy
    fit = build_model("soft_ransac", num_hypotheses=64, threshold=5e-4, alpha=200.0)(
        batch["points"], batch["mask"], generator=torch.Generator().manual_seed(0)
    )
    assert fit.found.all() and ((fit.volume - truth).abs() / truth).median() < 0.2


def test_differentiable_minimal_solve_matches_solve_and_zeroes_singular_gradients():
    from greenhouse_vision.models.ops.minimal import solve_minimal, solve_minimal_differentiable

    generator = torch.Generator().manual_seed(0)
    rows = torch.randn(3, 9, 10, generator=generator, dtype=torch.float64)
    rows[2, 1] = rows[2, 0]  # a singular sample
    coeffs, ok = solve_minimal_differentiable(rows)
    expected, expected_ok = solve_minimal(rows)
    assert ok.tolist() == expected_ok.tolist() == [True, True, False]
    torch.testing.assert_close(coeffs, expected)
    assert torch.autograd.gradcheck(lambda r: solve_minimal_differentiable(r)[0], (rows[:2].clone().requires_grad_(),))
    leaf = rows.clone().requires_grad_()
    solve_minimal_differentiable(leaf)[0].sum().backward()
    assert torch.isfinite(leaf.grad).all() and leaf.grad[2].abs().sum() == 0


def test_gradcheck_per_cloud_threshold():
    generator = torch.Generator().manual_seed(0)
    center, semiaxes, rotation = random_ellipsoids(2, generator=generator)
    points = surface_points(center, semiaxes, rotation, 14, generator)
    points = points + 1e-3 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    model = SoftRansacEllipsoid(num_hypotheses=6, threshold=0.01, alpha=5.0, refit_top=2, refit_iterations=2)

    def volume(threshold):
        return model(points, generator=torch.Generator().manual_seed(1), threshold=threshold).volume

    threshold = torch.tensor([0.002, 0.004], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(volume, (threshold,), eps=1e-8, atol=1e-5)
    # a per-cloud threshold in metres is the constructor's threshold, cloud by cloud
    for tau in (0.002, 0.004):
        given = volume(torch.full((2,), tau, dtype=torch.float64))
        built = SoftRansacEllipsoid(num_hypotheses=6, threshold=tau, alpha=5.0, refit_top=2, refit_iterations=2)
        torch.testing.assert_close(given, built(points, generator=torch.Generator().manual_seed(1)).volume)


def test_volume_and_its_std_are_the_hypotheses_softmax_mean_and_spread(noisy):
    batch, _ = noisy
    fit = SoftRansacEllipsoid(num_hypotheses=64, alpha=20.0)(
        batch["points"], batch["mask"], generator=torch.Generator().manual_seed(3)
    )
    weights, volumes = fit.hypothesis_weights, fit.hypothesis_volumes
    mean = (weights * volumes).sum(1)
    torch.testing.assert_close(fit.volume, mean)
    torch.testing.assert_close(fit.volume_std, ((weights * (volumes - mean[:, None]) ** 2).sum(1)).sqrt() * fit.found)
    assert fit.found.all() and (fit.volume_std > 0).all()


def test_the_soft_fitter_filters_hypotheses_as_the_hard_one_does():
    import inspect

    soft = inspect.signature(SoftRansacEllipsoid.__init__).parameters
    for name in ("max_axis_ratio", "max_axis_factor", "min_semiaxis", "max_semiaxis"):
        assert soft[name].default == DEFAULTS[name], name


@pytest.mark.parametrize("alpha", [1.0, 1000.0])
def test_fused_scores_and_gradients_match_the_plain_formula(noisy, alpha):
    # at α = 1000 most hypotheses get a negligible softmax weight and the fused backward skips them
    from greenhouse_vision.models.ellipsoid import prepare_points
    from greenhouse_vision.models.ops import monomials
    from greenhouse_vision.models.ops.soft_score import fused_soft_scores, fused_soft_scores_naive

    batch, _ = noisy
    prepared = prepare_points(batch["points"], batch["mask"], 3, 9)
    design = monomials(prepared.normalized).requires_grad_()
    generator = torch.Generator().manual_seed(0)
    fit = SoftRansacEllipsoid(num_hypotheses=96, threshold=5e-4)(batch["points"], batch["mask"], generator=generator)
    noise = torch.randn(len(fit.coefficients), 96, 10, generator=generator, dtype=torch.float64)
    # from near the fit to far from it; never exactly through a point, where |f| has a kink (and the plain
    # formula's clamp of d² at 1e-12 zeroes the gradient while the fused one keeps sign(f)/‖∇f‖)
    spread = torch.linspace(0.01, 0.3, 96, dtype=torch.float64).view(1, -1, 1)
    coefficients = (fit.coefficients.unsqueeze(1) + spread * noise).requires_grad_()
    weights = batch["mask"].double().requires_grad_()
    tau = torch.full((len(coefficients),), 0.02, dtype=torch.float64, requires_grad=True)
    values = torch.rand(len(coefficients), 96, generator=generator, dtype=torch.float64)

    def loss(score):
        return (torch.softmax(alpha * score / weights.sum(-1, keepdim=True), dim=1) * values).sum()

    fused = fused_soft_scores(design, coefficients, tau, 5.0 / tau, weights)
    plain = fused_soft_scores_naive(design, coefficients, tau, 5.0 / tau, weights)
    torch.testing.assert_close(fused, plain)
    probability = torch.softmax(alpha * plain / weights.sum(-1, keepdim=True), dim=1)
    skipped = (probability < 1e-12 * probability.amax(1, keepdim=True)).float().mean()
    assert (skipped > 0.5) if alpha > 1 else (skipped == 0)
    inputs = (design, coefficients, weights, tau)
    for got, expected in zip(torch.autograd.grad(loss(fused), inputs), torch.autograd.grad(loss(plain), inputs)):
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)


def test_fused_gradients_of_weights_and_threshold_alone_and_where_the_gradient_vanishes():
    """Gradients for the weights and τ only, over more hypotheses than one chunk; and a point 10 µm (normalised)
    from two spheres' centre, where ‖∇f‖² = 4e-10 is below the floor and the plain formula's clamp passes no
    gradient through ‖∇f‖ (for the tiny sphere, r² = 1e-5, that point's distance is near τ)."""
    from greenhouse_vision.models.ops import monomials
    from greenhouse_vision.models.ops.soft_score import fused_soft_scores, fused_soft_scores_naive

    generator = torch.Generator().manual_seed(2)
    points = torch.randn(2, 40, 3, generator=generator, dtype=torch.float64)
    points[:, 0] = torch.tensor([1e-5, 0.0, 0.0], dtype=torch.float64)
    sphere = torch.tensor([1.0, 1, 1, 0, 0, 0, 0, 0, 0, -1], dtype=torch.float64)
    coefficients = sphere + 0.2 * torch.randn(2, 80, 10, generator=generator, dtype=torch.float64)
    coefficients[:, 0] = sphere
    coefficients[:, 1] = sphere * torch.tensor([1.0] * 9 + [1e-5], dtype=torch.float64)
    values = torch.rand(2, 80, generator=generator, dtype=torch.float64)
    for needs in (("weights", "tau"), ("coefficients", "points")):
        weights = torch.rand(2, 40, generator=generator, dtype=torch.float64).requires_grad_("weights" in needs)
        tau = torch.tensor([0.3, 0.5], dtype=torch.float64, requires_grad="tau" in needs)
        theta = coefficients.clone().requires_grad_("coefficients" in needs)
        cloud = points.clone().requires_grad_("points" in needs)
        inputs = [t for t in (weights, tau, theta, cloud) if t.requires_grad]
        grads = []
        for score in (fused_soft_scores, fused_soft_scores_naive):
            value = (score(monomials(cloud), theta, tau, 5.0 / tau, weights) * values).sum()
            grads.append(torch.autograd.grad(value, inputs))
        for got, expected in zip(*grads):
            torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)


def test_the_plain_formulas_gradient_is_finite_at_a_point_on_the_quadric():
    from greenhouse_vision.models.ops import monomials
    from greenhouse_vision.models.ops.soft_score import fused_soft_scores_naive

    points = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.6, 0.8], [0.3, 0.2, 0.1]]], dtype=torch.float64)
    sphere = torch.tensor([[[1.0, 1, 1, 0, 0, 0, 0, 0, 0, -1]]], dtype=torch.float64, requires_grad=True)
    tau = torch.tensor([0.1], dtype=torch.float64)
    score = fused_soft_scores_naive(monomials(points), sphere, tau, 5.0 / tau, torch.ones(1, 3, dtype=torch.float64))
    (gradient,) = torch.autograd.grad(score.sum(), sphere)
    assert torch.isfinite(gradient).all() and gradient.abs().sum() > 0

"""The hard fitter through the batched torch call of the fitters (`models.ransac.RansacEllipsoid`): known answers,
the thesis's loop, seeds and batches, segmentation, the size and extent bounds, the refinement and the prior."""

import math

import numpy as np
import pytest
import torch

from greenhouse_vision.models import build_model
from greenhouse_vision.models.fitter import RansacFitter, silhouette_widths
from greenhouse_vision.models.fitter import polish as polish_module
from greenhouse_vision.models.fitter import ransac as ransac_module
from greenhouse_vision.models.fitter.result import STATUS_NO_ELLIPSOID
from greenhouse_vision.models.ransac import CLASSIC, RansacEllipsoid
from greenhouse_vision.trainers.fit_study import search_threshold
from tests.conftest import random_ellipsoids, surface_points
from tests.models.fitter.batched import central_components, crop_window
from tests.models.fitter.naive import ransac_naive


def _partial_view_with_outliers(batch, num_points, noise, num_outliers, box, cap, generator):
    """Noisy partial views of random ellipsoids plus uniform outliers in a ``box``-metre cube around each."""
    center, semiaxes, rotation = random_ellipsoids(batch, 3, generator)
    points = surface_points(center, semiaxes, rotation, num_points, generator, cap=cap)
    points = points + noise * torch.randn(points.shape, generator=generator, dtype=torch.float64)
    shape = (batch, num_outliers, 3)
    outliers = center[:, None] + box * (torch.rand(shape, generator=generator, dtype=torch.float64) - 0.5)
    return center, semiaxes, rotation, torch.cat([points, outliers], dim=1)


def _relative(a, b):
    return ((a - b).abs() / b.abs()).max()


def test_known_answer_noiseless_full_and_partial(generator):
    center, semiaxes, rotation = random_ellipsoids(4, 3, generator)
    for cap in (None, 0.2):  # whole surface, then a partial view
        points = surface_points(center, semiaxes, rotation, 300, generator, cap=cap)
        # a cap in the ellipsoid's own frame is not what a camera sees (its silhouette can be half the fruit's):
        # no extent bound for it
        extent = 1.3 if cap is None else None
        fit = RansacEllipsoid(num_hypotheses=200, threshold=1e-5, max_crop_extent=extent)(points, generator=generator)
        assert fit.found.all()
        assert _relative(fit.semiaxes, semiaxes) < 1e-6
        assert (fit.center - center).abs().max() < 1e-6 * semiaxes.max()
        assert _relative(fit.volume, 4 / 3 * math.pi * semiaxes.prod(-1)) < 1e-6
        assert (fit.num_inliers == 300).all()


@pytest.mark.parametrize("residual", ["sampson", "algebraic"])
def test_naive_and_fast_agree(residual):
    dim = 3
    generator = torch.Generator().manual_seed(5)
    center, semiaxes, rotation = random_ellipsoids(3, dim, generator)
    points = surface_points(center, semiaxes, rotation, 120, generator)
    points = points + 2e-4 * torch.randn(points.shape, generator=generator, dtype=torch.float64)
    outliers = center[:, None] + 0.05 * (torch.rand(3, 30, dim, generator=generator, dtype=torch.float64) - 0.5)
    points = torch.cat([points, outliers], dim=1)
    threshold = 5e-4
    fitter = RansacEllipsoid(
        **CLASSIC,
        num_hypotheses=300,
        threshold=threshold,
        residual=residual,
        confidence=None,
        local_optimization=False,
        refit=False,
        chunk_elements=150 * 64,
    )
    seeds = torch.tensor([9, 10, 11])
    fit = fitter(points, seeds=seeds)
    for b in range(3):
        subsets = ransac_module._default_sampler(np.ones(points.shape[1], bool), 300, int(seeds[b]))
        naive = ransac_naive(points[b].numpy(), subsets, threshold, residual)
        assert naive["found"] and bool(fit.found[b])
        assert naive["num_valid"] == int(fit.num_valid_hypotheses[b])
        assert np.array_equal(naive["inliers"], fit.inliers[b].numpy())
        np.testing.assert_allclose(naive["semiaxes"], fit.semiaxes[b].numpy(), rtol=1e-8)
        np.testing.assert_allclose(naive["center"], fit.center[b].numpy(), atol=1e-10)


def test_same_seed_same_result_and_chunking_invariance(generator):
    center, semiaxes, rotation = random_ellipsoids(2, 3, generator)
    points = surface_points(center, semiaxes, rotation, 200, generator).float()
    points = points + 3e-4 * torch.randn(points.shape, generator=generator)
    results = []
    for chunk in (1 << 22, 2 * 200 * 37):  # one chunk, then many uneven ones
        fitter = RansacEllipsoid(num_hypotheses=500, threshold=1e-3, confidence=None, chunk_elements=chunk)
        results.append(fitter(points, generator=torch.Generator().manual_seed(3)))
    again = RansacEllipsoid(num_hypotheses=500, threshold=1e-3, confidence=None)(
        points, generator=torch.Generator().manual_seed(3)
    )
    for other in (results[1], again):
        torch.testing.assert_close(results[0].semiaxes, other.semiaxes, rtol=0, atol=0)
        assert torch.equal(results[0].inliers, other.inliers)


def test_outliers_ransac_beats_least_squares(generator):
    center, semiaxes, rotation, points = _partial_view_with_outliers(8, 400, 2e-4, 100, 0.12, 0.3, generator)
    truth = 4 / 3 * math.pi * semiaxes.prod(-1)
    errors = {}
    for name in ("ransac", "llsq", "direct"):
        kwargs = {"threshold": 6e-4} if name == "ransac" else {}
        fit = build_model(name, **kwargs)(points, generator=generator)
        errors[name] = float(torch.nan_to_num((fit.volume - truth).abs() / truth, nan=1.0).mean())
    assert errors["ransac"] < 0.05
    assert errors["ransac"] < min(errors["llsq"], errors["direct"]) / 3


def test_adaptive_stopping_draws_fewer(generator):
    center, semiaxes, rotation = random_ellipsoids(2, 3, generator)
    points = surface_points(center, semiaxes, rotation, 200, generator)
    fitter = RansacEllipsoid(num_hypotheses=5000, threshold=1e-5, confidence=0.99, chunk_elements=2 * 200 * 100)
    fit = fitter(points, generator=generator)
    assert fit.found.all() and int(fit.num_hypotheses[0]) < 5000


def test_bad_clouds_give_found_false(generator):
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    good = surface_points(center, semiaxes, rotation, 50, generator)[0]
    planar = good.clone()
    planar[:, 2] = 1.0  # coplanar
    collinear = torch.zeros(50, 3, dtype=torch.float64)
    collinear[:, 0] = torch.linspace(0, 1, 50, dtype=torch.float64)
    duplicates = good[:1].expand(50, 3).clone()
    few = good.clone()
    points = torch.stack([good, planar, collinear, duplicates, few, good])
    mask = torch.ones(6, 50, dtype=torch.bool)
    mask[4, 8:] = False  # only 8 valid points
    mask[5] = False  # empty
    fit = RansacEllipsoid(num_hypotheses=200, threshold=1e-5)(points, mask, generator=generator)
    assert fit.found.tolist() == [True, False, False, False, False, False]
    assert torch.isnan(fit.volume[1:]).all() and torch.isnan(fit.center[1:]).all()
    assert (fit.num_inliers[1:] == 0).all()


def test_nan_points_are_dropped_and_counted(generator):
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    points = surface_points(center, semiaxes, rotation, 100, generator)
    points[0, :7] = float("nan")
    points[0, 7, 1] = float("inf")
    fit = RansacEllipsoid(num_hypotheses=200, threshold=1e-5)(points, generator=generator)
    assert fit.found.all() and int(fit.num_dropped_points[0]) == 8
    assert int(fit.num_inliers[0]) == 92 and not fit.inliers[0, :8].any()
    assert _relative(fit.semiaxes, semiaxes) < 1e-6


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"threshold": 0.0}, "threshold must be a number > 0"),
        ({"threshold": -1e-3}, "threshold must be a number > 0"),
        ({"threshold": float("inf")}, "threshold must be a number > 0 and finite"),
        ({"num_hypotheses": 0}, "num_hypotheses must be an integer ≥ 1"),
        ({"residual": "euclid"}, "residual must be one of"),
        ({"confidence": 1.5}, r"confidence must be a number in \(0, 1\) or None"),
        ({"max_axis_ratio": 0}, "max_axis_ratio must be"),
        ({"dim": 2}, "ellipsoids only"),
        ({"restarts": 0}, "restarts must be an integer ≥ 1"),
        ({"restarts": 1.5}, "restarts must be an integer ≥ 1"),
        ({"restarts": True}, "restarts must be an integer ≥ 1"),
        ({"rescale_window": 0.5}, "rescale_window must be a number ≥ 1"),
        ({"rescale_window": float("nan")}, "rescale_window must be a number ≥ 1"),
        ({"rescale_window": True}, "rescale_window must be a number ≥ 1"),
        ({"lo_candidates": 0}, "lo_candidates must be an integer ≥ 1"),
        ({"fruit": "melon"}, "fruit must be one of"),
        ({"thresold": 0.002}, "did you mean 'threshold'"),
        ({"grazing": -0.1}, r"grazing must be a number in \[0, 1\]"),
        ({"grazing": True}, r"grazing must be a number in \[0, 1\]"),
        ({"lateral_noise": 2.0}, r"lateral_noise must be a number in \[0, 1\]"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RansacEllipsoid(**kwargs)


def test_bad_inputs():
    fitter = RansacEllipsoid()
    with pytest.raises(ValueError, match=r"points must have shape \(B, N, 3\), got \(10, 3\)"):
        fitter(torch.zeros(10, 3))
    with pytest.raises(ValueError, match="floating-point"):
        fitter(torch.zeros(1, 10, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="mask must be a bool tensor"):
        fitter(torch.zeros(1, 10, 3), torch.ones(1, 10))
    with pytest.raises(ValueError, match="points must be a torch.Tensor"):
        fitter(np.zeros((1, 10, 3)))


def test_threshold_search_prefers_noise_sized_threshold(generator):
    center, semiaxes, rotation, points = _partial_view_with_outliers(6, 300, 3e-4, 75, 0.1, 0.2, generator)
    truth = {
        "center": center,
        "semiaxes": semiaxes,
        "rotation": rotation,
        "volume": 4 / 3 * math.pi * semiaxes.prod(-1),
    }
    fitter = RansacEllipsoid(**CLASSIC, num_hypotheses=500)
    default = fitter.threshold
    best, scores = search_threshold(fitter, [(points, None, truth)], [1e-5, 8e-4, 0.02], metric="iou")
    assert best == 8e-4 and scores[8e-4] > scores[1e-5] and scores[8e-4] > scores[0.02]
    assert fitter.threshold == default  # restored
    best_rve, _ = search_threshold(fitter, [(points, None, truth)], [1e-5, 8e-4, 0.02], metric="rve")
    assert best_rve == 8e-4
    with pytest.raises(ValueError, match="metric must be one of"):
        search_threshold(fitter, [], [1e-3], metric="f1")


@pytest.mark.parametrize("geometric", [False, True])
def test_a_crop_gets_the_same_fit_at_every_batch_size_and_position(geometric):
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.trainers.evaluation import crop_seed

    crops = [
        generate_crop(named_set(name), 0, i) for name in ("realsense_segment", "realsense_clutter") for i in range(16)
    ]
    fitter = RansacEllipsoid(threshold=0.002, geometric=geometric)

    def volumes(batch_size, reverse=False):
        order = list(range(len(crops)))[:: -1 if reverse else 1]
        out = {}
        for start in range(0, len(order), batch_size):
            chunk = [crops[i] for i in order[start : start + batch_size]]
            batch = collate_crops(chunk, dtype=torch.float64)
            seeds = torch.tensor([crop_seed(c) for c in chunk])
            fit = fitter(batch["points"], batch["mask"], seeds=seeds)
            for i, volume, drawn in zip(order[start : start + batch_size], fit.volume.tolist(), fit.num_hypotheses):
                out[i] = (volume, int(drawn))
        return out

    reference = volumes(1)
    assert len({drawn for _, drawn in reference.values()}) > 1  # the adaptive stop is each cloud's own
    for batch_size, reverse in ((7, False), (32, False), (32, True)):
        got = volumes(batch_size, reverse)
        for i, (volume, drawn) in reference.items():
            assert got[i][1] == drawn
            assert got[i][0] == pytest.approx(volume, rel=1e-9, nan_ok=True), (i, batch_size)


def test_the_geometric_refinement_keeps_exact_fits_and_grows_shrunken_noisy_ones(generator):
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.trainers.evaluation import crop_seed

    center, semiaxes, rotation = random_ellipsoids(3, 3, generator)
    points = surface_points(center, semiaxes, rotation, 300, generator, cap=0.3)
    plain = RansacEllipsoid(num_hypotheses=200, threshold=1e-5, max_crop_extent=None, geometric=False, roundness=None)
    polished = RansacEllipsoid(num_hypotheses=200, threshold=1e-5, max_crop_extent=None, roundness=None)
    exact = plain(points, generator=torch.Generator().manual_seed(1))
    refined = polished(points, generator=torch.Generator().manual_seed(1))
    assert refined.found.all() and _relative(refined.volume, exact.volume) < 1e-6  # noiseless: nothing to move
    # crops through the D435 model: the reweighted refits come out small, the geometric fit less so
    crops = [generate_crop(named_set("realistic"), 0, i) for i in range(24)]
    batch = collate_crops(crops, dtype=torch.float64)
    seeds = torch.tensor([crop_seed(c) for c in crops])
    true = torch.tensor([c.volume for c in crops], dtype=torch.float64)
    ratios = {}
    fitters = {"plain": RansacEllipsoid(geometric=False, roundness=None), "geometric": RansacEllipsoid(roundness=None)}
    for label, fitter in fitters.items():
        fit = fitter(batch["points"], batch["mask"], seeds=seeds)
        ratios[label] = (fit.volume[fit.found] / true[fit.found]).median()
    assert ratios["plain"] < ratios["geometric"] <= 1.05
    with pytest.raises(ValueError, match="geometric must be True or False"):
        RansacEllipsoid(geometric="yes")


def _shadow(fit) -> torch.Tensor:
    """Each fit's silhouette seen from the origin: its shape matrix projected across the line of sight, as the 3 × 3
    operator ``Π M Π`` with ``Π = I − v vᵀ`` (no basis of the plane to choose)."""
    view = fit.center / fit.center.norm(dim=-1, keepdim=True)
    shape = fit.rotation @ torch.diag_embed(fit.semiaxes.square()) @ fit.rotation.transpose(1, 2)
    across = torch.eye(3, dtype=view.dtype) - view.unsqueeze(-1) * view.unsqueeze(-2)
    return across @ shape @ across


def test_the_roundness_prior_draws_far_depths_towards_the_silhouette_and_keeps_the_silhouette():
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.trainers.evaluation import crop_seed

    crops = [generate_crop(named_set("realistic"), 0, i) for i in range(120)]
    batch = collate_crops(crops, dtype=torch.float64)
    seeds = torch.tensor([crop_seed(c) for c in crops])
    true = torch.tensor([c.volume for c in crops], dtype=torch.float64)
    own = RansacEllipsoid(roundness=None)(batch["points"], batch["mask"], seeds=seeds)
    drawn = RansacEllipsoid()(batch["points"], batch["mask"], seeds=seeds)
    assert torch.equal(own.found, drawn.found) and torch.equal(own.inliers, drawn.inliers)
    found = own.found
    # the depth alone moves: the silhouette seen from the camera stays (to rounding; the volume moves up to 40 %)
    assert torch.allclose(_shadow(drawn[found]), _shadow(own[found]), rtol=1e-6, atol=1e-12)
    error = lambda fit: (fit.volume[found] / true[found] - 1).abs().mean()  # noqa: E731
    assert error(drawn) < 0.9 * error(own)  # D435-like crops: their depths are the noisiest part of the fit
    # crops not in a camera frame (centred on the origin) have no line of sight: untouched
    middle = batch["points"].nan_to_num(0.0).sum(1, keepdim=True) / batch["mask"].sum(1).view(-1, 1, 1)
    centred = batch["points"] - middle
    a = RansacEllipsoid(roundness=None, max_crop_extent=None)(centred, batch["mask"], seeds=seeds)
    b = RansacEllipsoid(max_crop_extent=None)(centred, batch["mask"], seeds=seeds)
    assert a.found.any() and torch.equal(a.volume.nan_to_num(-1.0), b.volume.nan_to_num(-1.0))
    for bad in (0.0, -0.1, float("inf"), "0.1"):
        with pytest.raises(ValueError, match="roundness must be a number > 0 and finite or None"):
            RansacEllipsoid(roundness=bad)
    with pytest.raises(ValueError, match="roundness_noise must be a number > 0 and finite"):
        RansacEllipsoid(roundness_noise=0)


def test_the_roundness_prior_starts_from_the_fit_the_refinement_kept(monkeypatch):
    """Where the refinement's answer fails the filters the fit keeps its unrefined ellipsoid, and the prior must start
    from that one, not from the rejected quadric: the same fits as without the refinement."""
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.trainers.evaluation import crop_seed

    crops = [generate_crop(named_set("realistic"), 0, i) for i in range(6)]
    batch = collate_crops(crops, dtype=torch.float64)
    seeds = torch.tensor([crop_seed(c) for c in crops])
    expected = RansacEllipsoid(geometric=False)(batch["points"], batch["mask"], seeds=seeds)

    def rejected(points, design, start, scale_sq, *args):  # a 30× longer first axis: no plausible fruit
        wrong = -start / start[-1]
        wrong[0] = wrong[0] / 900
        return wrong, True

    monkeypatch.setattr(polish_module, "geometric_refine", rejected)
    got = RansacEllipsoid()(batch["points"], batch["mask"], seeds=seeds)
    assert expected.found.any() and torch.equal(got.found, expected.found)
    assert torch.allclose(got.volume[got.found], expected.volume[expected.found], rtol=1e-9)


def test_the_geometric_refinement_runs_on_the_crops_inliers_at_twice_their_robust_sigma(monkeypatch):
    """What `_geometric` hands `geometric_refine`: every crop point within τ of the fit (not only the segmented
    component's; an even subset of them beyond GEOMETRIC_POINTS), and c = 2 × 1.4826 × their median Sampson
    distance, in the inliers' normalised frame."""
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.models.ops import monomials
    from greenhouse_vision.models.ops.hypotheses import squared_residuals
    from greenhouse_vision.trainers.evaluation import crop_seed

    crops = [generate_crop(named_set("realistic"), 0, i) for i in range(4)]
    batch = collate_crops(crops, dtype=torch.float64)
    seeds = torch.tensor([crop_seed(c) for c in crops])
    plain = RansacEllipsoid(geometric=False, roundness=None)(batch["points"], batch["mask"], seeds=seeds)
    seen = {"count": [], "scale_sq": []}
    refine = polish_module.geometric_refine

    def spy(points, design, start, scale_sq, *args):
        seen["count"].append(len(points))
        seen["scale_sq"].append(scale_sq)
        return refine(points, design, start, scale_sq, *args)

    monkeypatch.setattr(polish_module, "geometric_refine", spy)
    RansacEllipsoid(roundness=None)(batch["points"], batch["mask"], seeds=seeds)
    from tests.models.fitter.batched import even_subset

    inliers = plain.inliers & plain.found.unsqueeze(-1)
    assert int(inliers.sum(1).max()) > ransac_module.GEOMETRIC_POINTS  # one crop refines on an even subset
    inliers = even_subset(inliers, ransac_module.GEOMETRIC_POINTS)
    found = [b for b in range(len(crops)) if bool(plain.found[b])]
    assert seen["count"] == [int(inliers[b].sum()) for b in found]  # the crop's inliers, whatever the component
    design = monomials(torch.where(batch["mask"].unsqueeze(-1), batch["points"], torch.zeros_like(batch["points"])))
    distance = squared_residuals(design, plain.coefficients.nan_to_num(0.0).unsqueeze(1), "sampson")[:, 0].sqrt()
    for call, b in enumerate(found):
        chosen = batch["points"][b][inliers[b]]
        scale = (chosen - chosen.mean(0)).square().sum(-1).mean().sqrt()  # the RMS radius, as prepare_points
        sigma = 1.4826 * distance[b][inliers[b]].median() / scale  # the Sampson distance scales with the frame
        assert float(seen["scale_sq"][call]) == pytest.approx(float((2 * sigma) ** 2), rel=1e-6)


def _board(count: int, center: torch.Tensor, half: float, generator, noise: float = 5e-4) -> torch.Tensor:
    """A flat board ``(1, count, 3)`` facing the camera at ``center`` (metres), ``2·half`` wide."""
    xy = (2 * torch.rand(1, count, 2, generator=generator, dtype=torch.float64) - 1) * half
    z = noise * torch.randn(1, count, 1, generator=generator, dtype=torch.float64)
    return center + torch.cat([xy, z], dim=-1)


def test_no_five_litre_tomato_the_size_bounds_say_why():
    generator = torch.Generator().manual_seed(4)
    center, _, rotation = random_ellipsoids(1, 3, generator)
    semiaxes = torch.tensor([[0.15, 0.12, 0.1]], dtype=torch.float64)  # 7.5 litres: no fruit the presets know
    points = surface_points(center, semiaxes, rotation, 400, generator, cap=0.3)
    fit = RansacEllipsoid()(points, generator=torch.Generator().manual_seed(0))
    assert not fit.found.item() and fit.reasons() == ["no ellipsoid passes the shape and size filters"]
    unbounded = RansacEllipsoid(fruit=None)(points, generator=torch.Generator().manual_seed(0))
    assert unbounded.found.item() and _relative(unbounded.semiaxes, semiaxes) < 1e-3
    assert RansacEllipsoid(fruit="tangerine").max_semiaxis < RansacEllipsoid(fruit="apple").max_semiaxis
    assert RansacEllipsoid(fruit="tomato", max_semiaxis=0.2).max_semiaxis == 0.2  # explicit bounds win
    tomato = RansacEllipsoid(fruit="tomato", min_semiaxis=0.004)
    assert (tomato.min_semiaxis, tomato.max_semiaxis) == (0.004, RansacEllipsoid(fruit="tomato").max_semiaxis)
    with pytest.raises(ValueError, match="fruit must be one of"):
        RansacEllipsoid(fruit="melon")


def test_a_board_bigger_than_the_fruit_gives_way_to_the_fruit():
    """The board behind the fruit is bigger, but the fruit fills the centre: it is the first component, the board the
    second, and the fit is the fruit's."""
    points = _board_and_fruit(5)
    components = central_components(points, candidates=2)
    assert components[0, 0, 600:].float().mean() > 0.9 and not components[0, 0, :600].any()
    assert components[0, 1, :600].float().mean() > 0.9 and not components[0, 1, 600:].any()
    fit = RansacEllipsoid()(points, generator=torch.Generator().manual_seed(0))
    assert fit.found.item() and _relative(fit.volume, torch.tensor(4 / 3 * math.pi * 0.03 * 0.028 * 0.025)) < 0.03
    assert fit.inliers[0, 600:].float().mean() > 0.9 and not fit.inliers[0, :600].any()


def test_when_the_first_component_gives_no_fruit_the_next_is_fitted(monkeypatch):
    """Components handed over board first (as a leaf or the board can come first): the board gives no ellipsoid,
    the next component is fitted; with one candidate only the board is tried."""
    points = _board_and_fruit(5)
    board = torch.zeros(1, 3, points.shape[1], dtype=torch.bool)
    board[0, 0, :600], board[0, 1, 600:] = True, True

    def board_first(points, mask, candidates):
        return board[0, :candidates].numpy()

    monkeypatch.setattr(ransac_module, "central_components", board_first)
    fit = RansacEllipsoid()(points, generator=torch.Generator().manual_seed(0))
    assert fit.found.item() and _relative(fit.volume, torch.tensor(4 / 3 * math.pi * 0.03 * 0.028 * 0.025)) < 0.03
    assert fit.inliers[0, 600:].float().mean() > 0.9 and not fit.inliers[0, :600].any()
    alone = RansacEllipsoid(segment_candidates=1)(points, generator=torch.Generator().manual_seed(0))
    assert not alone.found.item() and alone.reasons() == ["no ellipsoid passes the shape and size filters"]


def _board_and_fruit(seed: int) -> torch.Tensor:
    """A fruit in front of a board twice its width (the board is the bigger component, the fruit the central one)."""
    generator = torch.Generator().manual_seed(seed)
    center = torch.tensor([[0.0, 0.0, 0.8]], dtype=torch.float64)
    semiaxes = torch.tensor([[0.03, 0.028, 0.025]], dtype=torch.float64)
    fruit = surface_points(center, semiaxes, torch.eye(3, dtype=torch.float64).unsqueeze(0), 250, generator, cap=0.0)
    fruit = fruit + 3e-4 * torch.randn(fruit.shape, generator=generator, dtype=torch.float64)
    return torch.cat([_board(600, torch.tensor([0.0, 0.0, 0.95], dtype=torch.float64), 0.06, generator), fruit], 1)


def test_hard_and_hopeless_crops_get_the_same_answer_in_a_batch_as_alone():
    """Two crops that need their second component, a board alone (no ellipsoid) and a plain fruit, padded into
    one batch: each row is what that crop gets alone, reasons included."""
    generator = torch.Generator().manual_seed(12)
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    crops = [
        _board_and_fruit(5),
        _board(500, torch.tensor([0.0, 0.0, 0.9], dtype=torch.float64), 0.05, generator),
        _board_and_fruit(6),
        surface_points(center, semiaxes, rotation, 300, generator, cap=0.2),
    ]
    width = max(crop.shape[1] for crop in crops)
    points = torch.zeros(len(crops), width, 3, dtype=torch.float64)
    mask = torch.zeros(len(crops), width, dtype=torch.bool)
    for row, crop in enumerate(crops):
        points[row, : crop.shape[1]], mask[row, : crop.shape[1]] = crop[0], True
    seeds = torch.tensor([11, 12, 13, 14])
    fitter = RansacEllipsoid()
    batch = fitter(points, mask, seeds=seeds)
    assert batch.found.tolist() == [True, False, True, True]
    assert batch.reasons()[1] == "no ellipsoid passes the shape and size filters"
    for row, crop in enumerate(crops):
        alone = fitter(crop, seeds=seeds[row : row + 1])
        assert batch.reasons()[row] == alone.reasons()[0]
        assert int(batch.num_inliers[row]) == int(alone.num_inliers[0])
        assert int(batch.num_valid_hypotheses[row]) == int(alone.num_valid_hypotheses[0])
        torch.testing.assert_close(batch.volume[row : row + 1], alone.volume, rtol=1e-9, atol=0, equal_nan=True)


def test_a_threshold_in_metres_at_one_metre_grows_as_depth_squared():
    """``depth_noise = k``: τ(z) = threshold + k·z² at each crop's median depth."""
    fitter = RansacEllipsoid(threshold=0.002, depth_noise=0.0025)
    points = torch.zeros(3, 5, 3, dtype=torch.float64)
    points[..., 2] = torch.tensor([[1.0] * 5, [0.5, 2.0, 2.0, 2.0, 9.0], [0.4] * 5], dtype=torch.float64)
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[2, 2:] = False
    expected = [0.002 + 0.0025, 0.002 + 0.0025 * 4, 0.002 + 0.0025 * 0.16]
    got = [fitter.fitter._threshold(points[b].numpy(), mask[b].numpy()) for b in range(3)]
    assert got == pytest.approx(expected, rel=1e-12)
    plain = RansacFitter(threshold=0.002)
    assert [plain._threshold(points[b].numpy(), mask[b].numpy()) for b in range(3)] == [0.002] * 3


def test_the_naive_reference_skips_a_singular_sample():
    """A minimal sample with repeated points has no solution: the reference goes on with the next ones."""
    generator = torch.Generator().manual_seed(13)
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    points = surface_points(center, semiaxes, rotation, 60, generator)[0].numpy()
    subsets = ransac_module._default_sampler(np.ones(60, bool), 20, 1)
    subsets[:3] = 0  # the first three samples: one point nine times
    naive = ransac_naive(points, subsets, threshold=1e-6)
    assert naive["found"] and naive["num_inliers"] == 60
    np.testing.assert_allclose(np.sort(naive["semiaxes"]), np.sort(semiaxes[0].numpy()), rtol=1e-6)


def test_a_fit_that_explains_little_of_the_fruit_is_rejected():
    """A surface patch inside a dense blob of scattered points, all one component: the ellipsoid explains < 30 %."""
    generator = torch.Generator().manual_seed(6)
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    surface = surface_points(center, semiaxes, rotation, 120, generator, cap=0.2)
    blob = center.unsqueeze(1) + semiaxes.max() * torch.randn(1, 800, 3, generator=generator, dtype=torch.float64)
    points = torch.cat([surface, blob], dim=1)
    fit = RansacEllipsoid(segment_candidates=1)(points, generator=torch.Generator().manual_seed(0))
    assert not fit.found.item() and fit.reasons() == ["the best ellipsoid explains too little of the fruit's points"]
    kept = RansacEllipsoid(segment_candidates=1, min_explained=0.0)(points, generator=torch.Generator().manual_seed(0))
    assert kept.found.item() and int(kept.num_inliers) < 0.3 * 920
    # without segmentation there is no component to explain: the thesis's fitter keeps the fit
    thesis_like = RansacEllipsoid(segment=False, num_hypotheses=5000)
    unsegmented = thesis_like(points, generator=torch.Generator().manual_seed(0))
    assert unsegmented.found.item() and int(unsegmented.num_inliers) < 0.3 * 920


def test_a_fit_explains_the_points_within_two_thresholds_of_it():
    """A 3 cm sphere (500 points) in a shell of 500 scattered points 1.2–1.8 τ or 2.5–3.5 τ off it (τ = 3 mm):
    with ``min_explained=0.6`` the first explains all (within 2 τ), the second only half."""
    generator = torch.Generator().manual_seed(3)
    for near, far, found in ((1.2, 1.8, True), (2.5, 3.5, False)):
        directions = torch.randn(1, 1000, 3, generator=generator, dtype=torch.float64)
        radius = torch.full((1, 1000, 1), 0.03, dtype=torch.float64)
        side = torch.where(torch.rand(1, 500, 1, generator=generator) < 0.5, -1.0, 1.0).double()
        radius[:, 500:] += side * 0.003 * (near + (far - near) * torch.rand(1, 500, 1, generator=generator))
        points = (
            torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64)
            + torch.nn.functional.normalize(directions, dim=-1) * radius
        )
        fit = RansacEllipsoid(min_explained=0.6, free_space=None)(points, seeds=torch.arange(1))
        assert fit.found.item() == found, (near, far)
        if found:
            assert (
                int(fit.num_inliers) == 500 and _relative(fit.volume, torch.tensor([4 / 3 * math.pi * 0.03**3])) < 1e-5
            )
        else:
            assert fit.reasons() == ["the best ellipsoid explains too little of the fruit's points"]


@pytest.mark.parametrize("dim", [2, 3])
def test_the_naive_references_ellipsoid_test_is_the_invariants_test(dim):
    """The reference fitter's own numpy test agrees with `is_ellipsoid` on random quadrics of every kind."""
    from greenhouse_vision.models.ops import is_ellipsoid
    from tests.models.fitter.naive import _naive_is_ellipsoid

    generator = torch.Generator().manual_seed(dim)
    coefficients = torch.randn(400, 6 if dim == 2 else 10, generator=generator, dtype=torch.float64)
    fast = is_ellipsoid(coefficients).tolist()
    naive = [_naive_is_ellipsoid(row.numpy(), dim) for row in coefficients]
    assert naive == fast and 20 < sum(fast) < 380  # both kinds drawn
    # by hand: an ellipse, a hyperbola with tr A · det M < 0, an imaginary ellipse (x² + y² + 1 = 0)
    if dim == 2:
        conics = [[1, 2, 0, 0, 0, -1], [2, -1, 0, 0, 0, 1], [1, 1, 0, 0, 0, 1]]
        assert [_naive_is_ellipsoid(np.array(c, dtype=float), 2) for c in conics] == [True, False, False]


def test_large_clouds_scored_on_a_subset_agree_with_scoring_every_point():
    generator = torch.Generator().manual_seed(7)
    center, semiaxes, rotation = random_ellipsoids(3, 3, generator)
    points = surface_points(center, semiaxes, rotation, 4000, generator, cap=0.1)
    points = points + 5e-4 * torch.randn(points.shape, generator=generator, dtype=torch.float64)
    seeds = torch.arange(3)
    subset = RansacEllipsoid(score_points=512)(points, seeds=seeds)
    full = RansacEllipsoid(score_points=None)(points, seeds=seeds)
    true = 4 / 3 * math.pi * semiaxes.prod(-1)
    assert subset.found.all() and full.found.all()
    assert _relative(subset.volume, true) < 0.02 and _relative(full.volume, true) < 0.02
    assert (subset.num_inliers > 0.9 * 4000).all()  # inliers are counted over every point


def test_hypotheses_are_scored_on_at_most_score_points_points(monkeypatch):
    """The search scores every hypothesis on ``score_points`` points of a large cloud and on every point of a
    small one (what keeps the cost per hypothesis bounded at any N)."""
    widths = []
    real = ransac_module.score_hypotheses

    def spy(design, coefficients, *args, **kwargs):
        widths.append((design.shape[0], coefficients.shape[0]))
        return real(design, coefficients, *args, **kwargs)

    monkeypatch.setattr(ransac_module, "score_hypotheses", spy)
    generator = torch.Generator().manual_seed(7)
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    for count, fitter, expected in (
        (4000, RansacEllipsoid(score_points=512), 512),
        (4000, RansacEllipsoid(score_points=None), 4000),
        (400, RansacEllipsoid(score_points=512), 400),
        (512, RansacEllipsoid(score_points=512), 512),
    ):
        points = surface_points(center, semiaxes, rotation, count, generator, cap=0.1)
        widths.clear()
        assert fitter(points, seeds=torch.arange(1)).found.item()
        searched = {width for width, hypotheses in widths if hypotheses > 1}  # the search's chunks
        assert searched == {expected}, (count, fitter.score_points, searched)


def test_nan_points_are_counted_when_segmenting():
    generator = torch.Generator().manual_seed(8)
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    points = surface_points(center, semiaxes, rotation, 300, generator, cap=0.2)
    points[0, :7] = torch.nan
    fit = RansacEllipsoid()(points, generator=torch.Generator().manual_seed(0))
    assert fit.found.item() and int(fit.num_dropped_points) == 7 and not fit.inliers[0, :7].any()


def test_the_rescaled_threshold_is_two_robust_sigmas_of_the_winners_residuals():
    """A sphere with radial noise σ = 0.4 mm: σ̂ from the median |r| within τ = 3 mm gives τ' ≈ 2σ (3σ with
    ``rescale=3``); with σ far below the floor, τ' is the 0.5 mm floor."""
    from greenhouse_vision.models.ellipsoid import prepare_points
    from greenhouse_vision.models.ops.hypotheses import far_design

    generator = torch.Generator().manual_seed(9)
    for sigma, factor, expected in ((4e-4, 2.0, 8e-4), (4e-4, 3.0, 1.2e-3), (1e-5, 2.0, 5e-4)):
        directions = torch.nn.functional.normalize(
            torch.randn(1, 4000, 3, generator=generator, dtype=torch.float64), dim=-1
        )
        radius = 0.03 + sigma * torch.randn(1, 4000, 1, generator=generator, dtype=torch.float64)
        center = torch.tensor([0.01, -0.02, 0.9], dtype=torch.float64)
        prepared = prepare_points(center + directions * radius, None, 3, 9)
        c, r = (center - prepared.centroid[0]) / prepared.scale[0], 0.03 / prepared.scale[0]
        sphere = torch.cat([torch.ones(3), torch.zeros(3), -2 * c, (c @ c - r**2).view(1)]).double().view(1, 1, 10)
        fitter = RansacFitter(rescale=factor)
        scale = float(prepared.scale[0])
        design = far_design(prepared.normalized, prepared.mask)[0].numpy()
        got = fitter._rescaled(design, sphere[0].numpy(), (fitter.threshold / scale) ** 2, np.ones(4000, bool), scale)
        assert math.sqrt(got) * scale == pytest.approx(expected, rel=0.08)


def test_float32_crops_get_the_float64_fit():
    """A noiseless D435 crop (1 mm depth steps only) whose refit quadric, cast to float32, was a 48 m ellipsoid:
    the ellipsoid is now computed in float64 and held to the size bounds in metres."""
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import D435, SceneConfig, render_realistic
    from greenhouse_vision.datasets.synthetic.realistic import D435_DEPTH
    from greenhouse_vision.datasets.synthetic.sets import rendered_to_crop
    from greenhouse_vision.trainers.evaluation import crop_seed

    generator = torch.Generator().manual_seed(19)  # the robustness sweep's crop 19 at depth_noise × 0
    fruit = ("tomato", "tangerine")[int(torch.randint(2, (), generator=generator))]
    scene = SceneConfig(fruit=fruit, distance=(0.3, 1.3))
    crop = rendered_to_crop(render_realistic(scene, D435().scaled(depth_noise=0.0), D435_DEPTH, generator), "c")
    seeds = torch.tensor([crop_seed(crop)])
    fits = {}
    for dtype in (torch.float32, torch.float64):
        batch = collate_crops([crop], dtype=dtype)
        fits[dtype] = RansacEllipsoid()(batch["points"], batch["mask"], seeds=seeds)
    single, double = fits[torch.float32], fits[torch.float64]
    assert single.found.item() and double.found.item() and single.volume.dtype == torch.float32
    assert float(single.semiaxes.max()) <= 0.08
    assert single.volume.item() == pytest.approx(double.volume.item(), rel=1e-3)


def test_when_the_central_component_gives_no_fit_it_is_tried_looser_before_the_next(monkeypatch):
    """The fruit (the central component) finds nothing within max_axis_ratio (forced here, as noise and a partial
    view do to oblate fruit): it is fitted again at relaxed_axis_ratio, and only then the board; without the
    relaxed retry the board comes next (and gives nothing)."""
    points = _board_and_fruit(5)
    calls, real_fit = [], RansacFitter._fit

    def strict_fails_on_the_fruit(self, points, mask, seed, window=None):
        fit = real_fit(self, points, mask, seed, window)
        on_fruit = bool(mask[600:].mean() > 0.9)
        calls.append(("fruit" if on_fruit else "board", self.max_axis_ratio))
        if on_fruit and self.max_axis_ratio == 2.0:
            fit.found, fit.status = False, STATUS_NO_ELLIPSOID
        return fit

    monkeypatch.setattr(RansacFitter, "_fit", strict_fails_on_the_fruit)
    fit = RansacEllipsoid()(points, seeds=torch.arange(1))
    assert calls == [("fruit", 2.0), ("fruit", 2.5)]
    assert fit.found.item() and _relative(fit.volume, torch.tensor(4 / 3 * math.pi * 0.03 * 0.028 * 0.025)) < 0.03
    calls.clear()
    fit = RansacEllipsoid(relaxed_axis_ratio=None)(points, seeds=torch.arange(1))
    assert calls[:2] == [("fruit", 2.0), ("board", 2.0)] and {ratio for _, ratio in calls} == {2.0}
    calls.clear()
    RansacEllipsoid(max_axis_ratio=3.0)(points, seeds=torch.arange(1))  # 2.5 is no looser than 3: no retry
    assert calls == [("fruit", 3.0)]


def _restart_crops():
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.trainers.evaluation import crop_seed

    crops = [generate_crop(named_set(name), 1, i) for name in ("realistic", "realsense_clutter") for i in range(5)]
    batch = collate_crops(crops, dtype=torch.float64)
    return batch["points"], batch["mask"], torch.tensor([crop_seed(c) for c in crops])


def test_restarts_answer_with_the_median_volume_of_independent_searches():
    """restarts=3 is three single searches from seeds s, s + stride, s + 2·stride (mod 2⁶³), answered by the one
    of the median volume: the same ellipsoid, inliers and status as that search alone."""
    points, mask, seeds = _restart_crops()
    stride = ransac_module.RESTART_STRIDE
    single = RansacEllipsoid()
    runs = [single(points, mask, seeds=torch.tensor([(int(s) + r * stride) % 2**63 for s in seeds])) for r in range(3)]
    got = RansacEllipsoid(restarts=3)(points, mask, seeds=seeds)
    picked_other_than_first = 0
    for i in range(len(seeds)):
        found = sorted((float(run.volume[i]), r) for r, run in enumerate(runs) if bool(run.found[i]))
        r = found[(len(found) - 1) // 2][1] if found else 0
        picked_other_than_first += r != 0
        expected = runs[r]
        assert bool(got.found[i]) == bool(expected.found[i]) and int(got.status[i]) == int(expected.status[i])
        assert float(got.volume[i]) == pytest.approx(float(expected.volume[i]), rel=1e-12, nan_ok=True)
        assert torch.equal(got.inliers[i], expected.inliers[i])
        torch.testing.assert_close(got.center[i], expected.center[i], equal_nan=True)
        assert int(got.num_hypotheses[i]) == sum(int(run.num_hypotheses[i]) for run in runs)
    assert picked_other_than_first > 0  # the restarts changed some answers: not the single search in disguise
    assert torch.equal(RansacEllipsoid(restarts=1)(points, mask, seeds=seeds).volume, runs[0].volume)


def test_restarts_take_the_lower_median_of_the_found_and_restart_zero_when_none(monkeypatch):
    points, mask, seeds = _restart_crops()
    points, mask, seeds = points[:3], mask[:3], seeds[:3]
    search = RansacFitter._fit
    # per crop, the three restarts' (volume, found): all found; one not found (lower median of two); none found
    plan = iter([3.0, 1.0, 2.0, 5.0, 9.0, 4.0, 7.0, 8.0, 6.0])
    found = iter([True, True, True, False, True, True, False, False, False])

    def fake(self, points, mask, seed, window=None):  # called crop by crop, restart by restart
        fit = search(self, points, mask, seed, window)
        fit.volume, fit.found = next(plan), next(found)
        return fit

    monkeypatch.setattr(RansacFitter, "_fit", fake)
    # the fits as the search left them (the refinement and the roundness prior would refit the planned volumes)
    got = RansacEllipsoid(restarts=3, segment=False, geometric=False, roundness=None)(points, mask, seeds=seeds)
    assert got.volume.tolist() == [2.0, 4.0, 7.0]
    assert got.found.tolist() == [True, True, False]


def test_restarted_fits_do_not_depend_on_the_batch():
    points, mask, seeds = _restart_crops()
    fitter = RansacEllipsoid(restarts=3)
    together = fitter(points, mask, seeds=seeds)
    for i in (0, 6, 9):
        alone = fitter(points[i : i + 1], mask[i : i + 1], seeds=seeds[i : i + 1])
        assert float(alone.volume[0]) == pytest.approx(float(together.volume[i]), rel=1e-9, nan_ok=True)
        assert int(alone.num_hypotheses[0]) == int(together.num_hypotheses[i])


def _central_patch(seed: int, half: float = 0.018) -> torch.Tensor:
    """The camera-facing points of a 3 cm sphere 1 m away that lie within ``half`` metres of its axis laterally:
    a crop whose window is narrower than the fruit (``2·half`` against 6 cm; noise 0.05 mm)."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(4000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    direction[:, 2] = -np.abs(direction[:, 2])
    points = np.array([0.0, 0.0, 1.0]) + 0.03 * direction + rng.normal(0, 5e-5, (4000, 3))
    keep = (np.abs(points[:, :2]) <= half).all(1)
    return torch.from_numpy(points[keep][:400])[None]


@pytest.mark.parametrize("settings", [{}, {"segment": False}, {"restarts": 3}])
def test_no_fit_is_wider_than_the_extent_bound_allows(settings):
    """The 6 cm sphere seen through a 3.6 cm window is 1.7× the crop: at the default bound (1.3×) no such fit is
    returned, whatever the path (segmented, not, restarts); with a looser bound or none it is found."""
    points = _central_patch(0)
    window = crop_window(points, torch.ones(points.shape[:2], dtype=torch.bool))[0].numpy()
    true = 4 / 3 * math.pi * 0.03**3
    fit = RansacEllipsoid(**settings)(points, seeds=torch.arange(1))
    if fit.found.item():  # a smaller shell may fit the patch; never one wider than the bound
        widths = silhouette_widths(fit.center[0].numpy(), fit.semiaxes[0].numpy(), fit.rotation[0].numpy())
        assert (widths <= 1.3 * 1.01 * window).all()
        assert fit.volume.item() < 0.5 * true
    else:
        assert fit.status.item() == STATUS_NO_ELLIPSOID
    for extent in (2.2, None):
        loose = RansacEllipsoid(**settings, max_crop_extent=extent)(points, seeds=torch.arange(1))
        assert loose.found.item() and abs(loose.volume.item() / true - 1) < 0.05, extent


def test_the_extent_bound_needs_a_camera_frame():
    """The same patch in an object-centred frame (z about 0) has no angular window: no bound, the sphere is found."""
    points = _central_patch(1) - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.isinf(crop_window(points, torch.ones(points.shape[:2], dtype=torch.bool))).all()
    fit = RansacEllipsoid()(points, seeds=torch.arange(1))
    assert fit.found.item() and abs(fit.volume.item() / (4 / 3 * math.pi * 0.03**3) - 1) < 0.05
    with pytest.raises(ValueError, match="max_crop_extent"):
        RansacEllipsoid(max_crop_extent=0)


def test_local_optimisation_that_stops_once_nothing_moves_gives_the_fit_of_every_round(monkeypatch):
    """LO ends at the first round in which no candidate improves (every later round would repeat it): the fits are
    those of running every round, and some fits do stop early."""
    from greenhouse_vision.datasets import collate_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set

    def every_round(self, design, threshold_sq, key, coeffs, iterations, context):
        rounds.append(iterations)
        for _ in range(iterations):
            weights = ransac_module.refit_weights(design, coeffs, threshold_sq, self.residual, self.marginal)
            refit, ok = ransac_module.weighted_refit(design, weights)
            ok = ok & self._filter(refit, context) & np.isfinite(key)
            new_key, _ = self._score(design, refit, threshold_sq, context)
            better = ok & (new_key >= key)
            key = np.where(better, new_key, key)
            coeffs = np.where(better[:, None], refit, coeffs)
        return key, coeffs

    refits = []
    original = ransac_module.weighted_refit
    monkeypatch.setattr(ransac_module, "weighted_refit", lambda *args: refits.append(1) or original(*args))
    batches = [collate_crops([generate_crop(named_set("realsense_clutter"), 0, i)]) for i in range(4)]
    fitter = RansacEllipsoid(lo_iterations=6)
    fits = lambda: [fitter(b["points"], b["mask"], seeds=torch.tensor([i])) for i, b in enumerate(batches)]  # noqa: E731
    fast = fits()
    fast_refits, rounds = len(refits), []
    monkeypatch.setattr(RansacFitter, "_optimize", every_round)
    slow = fits()
    assert fast_refits < sum(rounds)  # some LO stopped before its last round
    for one, other in zip(fast, slow):
        torch.testing.assert_close(one.coefficients, other.coefficients, rtol=0, atol=0, equal_nan=True)
        assert torch.equal(one.status, other.status) and torch.equal(one.inliers, other.inliers)


@pytest.mark.parametrize(
    "offsets, window, expected",
    [
        ({0.002: 40, 0.005: 60}, 1.0, 0.003),
        ({0.002: 40, 0.005: 60}, 3.0, 0.009),
        ({0.002: 40, 0.005: 60}, 5.0, 2 * 1.4826 * 0.005),
        ({0.001: 30, 0.0025: 25, 0.005: 45}, 3.0, 2 * 1.4826 * 0.001),
    ],
)
def test_the_noise_scale_after_the_search_is_read_wider_only_where_the_threshold_cuts_it(offsets, window, expected):
    """The rescaled LO's bound is k·σ̂ (σ̂ = 1.4826 × the median |r| of the winner's points within τ), kept within
    [floor, τ]; where k·σ̂ reaches τ, σ̂ is read again within w·τ and the bound kept within [floor, w·τ]. Points at
    given distances off a unit sphere, τ = 3 mm, k = 2. 2 mm (40) and 5 mm (60): within τ the median is 2 mm and
    k·σ̂ = 5.9 mm reaches τ; within 3τ the median is 5 mm and k·σ̂ = 14.8 mm is cut to 9 mm; within 5τ it stands.
    1 mm (30), 2.5 mm (25), 5 mm (45): within τ the median is 1 mm, k·σ̂ = 3.0 mm < τ, so nothing is read wider
    (within 3τ the median would be 2.5 mm)."""
    from greenhouse_vision.models.ops.quadric import monomials

    generator = torch.Generator().manual_seed(21)
    distance = torch.tensor([d for d, count in offsets.items() for _ in range(count)], dtype=torch.float64)
    distance = distance * torch.where(torch.arange(100) % 2 == 0, 1.0, -1.0).double()  # inside and outside
    direction = torch.nn.functional.normalize(torch.randn(100, 3, generator=generator, dtype=torch.float64), dim=-1)
    # a Sampson residual of d for a point at radius r: (r² − 1) / 2r = d  ⇒  r = d + √(d² + 1)
    points = direction * (distance + (distance.square() + 1).sqrt()).unsqueeze(-1)
    design = monomials(points)[None]
    sphere = torch.tensor([[[1.0, 1, 1, 0, 0, 0, 0, 0, 0, -1]]], dtype=torch.float64)
    fitter = RansacFitter(rescale_window=window)
    got = fitter._rescaled(design[0].numpy(), sphere[0].numpy(), 0.003**2, np.ones(100, dtype=bool), 1.0)
    assert math.sqrt(got) == pytest.approx(expected)


def _depth_image_crop(semiaxes, rng, sigma=0.0015, distance=1.0, focal=450.0):
    """An axis-aligned ellipsoid ``distance`` m down the optical axis as a depth camera sees it: every pixel's ray
    that meets it, its depth off by N(0, σ z²), so each point moves along its own ray."""
    semiaxes = np.asarray(semiaxes)
    center = np.array([0.0, 0.0, distance])
    half = int(semiaxes.max() / distance * focal) + 2
    u = np.arange(-half, half + 1) / focal
    uu, vv = np.meshgrid(u, u)
    rays = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], 1)
    inverse = 1 / semiaxes**2
    a, b = (rays**2 * inverse).sum(1), -2 * (rays * center * inverse).sum(1)
    disc = b * b - 4 * a * ((center**2 * inverse).sum() - 1)
    hit = disc > 0
    depth = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    return rays[hit] * (depth + rng.normal(0, sigma * depth**2, depth.shape))[:, None]


def test_a_depth_images_noise_model_fits_its_crops_closer():
    """Depth-image noise runs along the rays, so at the silhouette it runs along the skin: the Sampson distance takes
    those points for a deeper shell (volumes too large), the ray-noise residual (grazing 0) weighs each point by how
    far along its ray it is off, and its fits are closer (30 crops; on 200: MRVE 0.055 → 0.045, docs/results.md)."""
    rng = np.random.default_rng(0)
    shapes = [rng.permutation([0.03, 0.029, 0.024]) for _ in range(30)]
    crops = [torch.from_numpy(_depth_image_crop(s, rng)) for s in shapes]
    errors, medians = {}, {}
    for grazing in (1.0, 0.0):
        fitter = RansacEllipsoid(grazing=grazing, geometric=False, roundness=None)  # the residual alone
        fits = [fitter(c[None], seeds=torch.tensor([i])) for i, c in enumerate(crops)]
        assert all(bool(f.found[0]) for f in fits)
        ratio = np.array([float(f.volume[0]) / (4 / 3 * math.pi * np.prod(s)) for f, s in zip(fits, shapes)])
        errors[grazing], medians[grazing] = np.abs(ratio - 1).mean(), np.median(ratio)
    assert medians[1.0] > 1.03  # the Sampson distance's deeper shell
    assert errors[0.0] < 0.9 * errors[1.0]

"""The crop segmentation (`models.fitter.segment`): the label propagation equals a breadth-first search, and on
cluttered crops it keeps the fruit and drops the board, leaves and neighbours. Batches go through
`tests.models.fitter.batched`, one crop at a time."""

import numpy as np
import pytest
import torch

from greenhouse_vision.datasets import collate_crops
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.models.ransac import RansacEllipsoid
from tests.models.fitter import naive
from tests.models.fitter.batched import central_component, central_components, even_subset


def central_component_naive(points, mask=None):
    """`naive.central_component_naive` of each crop of a batch."""
    rows = [naive.central_component_naive(points[b].numpy(), None if mask is None else mask[b].numpy())
            for b in range(len(points))]  # fmt: skip
    return torch.from_numpy(np.stack(rows))


@pytest.fixture(scope="module")
def clutter():
    crops = [generate_crop(named_set("realsense_clutter"), 0, i) for i in range(8)]
    return crops, collate_crops(crops, dtype=torch.float64)


def test_matches_breadth_first_search(clutter):
    _, batch = clutter
    fast = central_component(batch["points"], batch["mask"], max_points=1024)  # no subset: the whole graph
    assert torch.equal(fast, central_component_naive(batch["points"], batch["mask"]))
    assert (fast <= batch["mask"]).all() and (fast.sum(1) > 0).all()


def test_keeps_the_fruit_and_drops_the_clutter(clutter):
    crops, batch = clutter
    kept = central_component(batch["points"], batch["mask"])
    fruit_kept, foreign = [], []
    for crop, mask in zip(crops, kept):
        fruit = torch.as_tensor(crop.inlier, dtype=torch.bool)
        mask = mask[: len(fruit)]
        fruit_kept.append(float((mask & fruit).sum() / fruit.sum()))
        foreign.append(float((mask & ~fruit).sum() / mask.sum()))
    # a leaf or a neighbour touching the fruit joins its component (one of these eight crops): medians, not all
    assert torch.tensor(fruit_kept).median() > 0.95 and torch.tensor(foreign).median() < 0.05
    assert sum(f < 0.1 for f in foreign) >= 6


def test_the_central_blob_wins_over_bigger_ones_at_the_sides():
    generator = torch.Generator().manual_seed(0)
    blob = lambda count, x: (
        torch.randn(1, count, 3, generator=generator, dtype=torch.float64) * 0.01 + torch.tensor([x, 0.0, 1.0])
    )
    points = torch.cat([blob(200, 0.0), blob(300, 0.1), blob(300, -0.1)], dim=1)  # the box is centred on the fruit
    kept = central_component(points)
    assert kept[0, :200].float().mean() > 0.95 and not kept[0, 200:].any()


def test_segmented_ransac_fits_the_fruit_not_the_clutter(clutter):
    crops, batch = clutter
    seeds = torch.arange(len(crops))
    true = torch.tensor([c.volume for c in crops], dtype=torch.float64)
    plain = RansacEllipsoid(segment=False, fruit=None)(batch["points"], batch["mask"], seeds=seeds)
    segmented = RansacEllipsoid()(batch["points"], batch["mask"], seeds=seeds)  # the default segments
    error = lambda fit: torch.where(fit.found, (fit.volume - true).abs() / true, torch.ones_like(true)).median()
    assert error(segmented) < 0.5 * error(plain)


def test_large_crops_are_segmented_on_a_subset_with_the_same_answer():
    generator = torch.Generator().manual_seed(1)
    blob = lambda count, x: (
        torch.randn(1, count, 3, generator=generator, dtype=torch.float64) * 0.01 + torch.tensor([x, 0.0, 1.0])
    )
    points = torch.cat([blob(1500, 0.0), blob(1200, 0.1), blob(1200, -0.1)], dim=1)
    for max_points in (256, 512):
        kept = central_component(points, max_points=max_points)
        assert kept[0, :1500].float().mean() > 0.95 and kept[0, 1500:].float().mean() < 0.01


def test_a_few_far_speckles_do_not_move_the_centre_off_the_fruit():
    """Stray points 20–43 cm to one side (D435 speckles, flying pixels) stretch the crop's bounding box so far that
    its middle misses the fruit and holds two of them; the window is the points' median and 5–95 % range, so the
    fruit stays the central component."""
    generator = torch.Generator().manual_seed(2)
    fruit = torch.randn(1, 300, 3, generator=generator, dtype=torch.float64) * 0.01 + torch.tensor([-0.77, 0.06, 0.96])
    far = [[-1.2, 0.06, 0.96], [-1.21, 0.07, 0.97], [-1.19, 0.05, 0.95], [-0.98, 0.06, 0.96], [-0.981, 0.06, 0.96]]
    far = torch.tensor([far], dtype=torch.float64)  # the last two sit in the middle of the bounding box
    points = torch.cat([fruit, far], dim=1)
    kept = central_component(points)
    assert kept[0, :300].float().mean() > 0.95 and not kept[0, 300:].any()


def test_candidates_come_most_central_first_and_empty_when_there_are_none():
    generator = torch.Generator().manual_seed(3)
    blob = lambda count, z: (
        torch.randn(1, count, 3, generator=generator, dtype=torch.float64) * 0.005 + torch.tensor([0.0, 0.0, z])
    )
    points = torch.cat([blob(120, 1.0), blob(80, 1.06)], dim=1)  # one behind the other: both central
    masks = central_components(points, candidates=3)
    assert masks.shape == (1, 3, 200)
    assert masks[0, 0, :120].float().mean() > 0.9 and not masks[0, 0, 120:].any()
    assert masks[0, 1, 120:].float().mean() > 0.9 and not masks[0, 1, :120].any()
    assert not (masks[0, 0] & masks[0, 1]).any()
    assert torch.equal(masks[:, 0], central_component(points))


def _ring_around_a_cap(generator) -> torch.Tensor:
    """A cap of 200 points (r ≤ 2.5 cm at 1 m) in front of the board, and the board as the camera sees it around the
    fruit's shadow: a flat ring of 700 points 3–8 cm from the centre, 10 cm behind (realsense_clutter's blow-ups)."""
    angle = 2 * torch.pi * torch.rand(900, generator=generator, dtype=torch.float64)
    u = torch.rand(900, generator=generator, dtype=torch.float64)
    radius = torch.cat([0.025 * u[:200].sqrt(), (0.03**2 + (0.08**2 - 0.03**2) * u[200:]).sqrt()])
    depth = torch.cat([1.0 - (0.03**2 - radius[:200].square()).sqrt(), torch.full((700,), 1.1, dtype=torch.float64)])
    points = torch.stack([radius * angle.cos(), radius * angle.sin(), depth], -1)
    return (points + 0.0005 * torch.randn(points.shape, generator=generator, dtype=torch.float64)).unsqueeze(0)


def test_the_fruit_in_the_middle_wins_over_the_bigger_ring_of_board_around_it():
    """The ring reaches into the central window (its inner edge is 3 cm from the centre, the window ±4 cm) and is
    2–3.5× the fruit's size, but the fruit holds most of the window's points: it comes first, the ring second."""
    points = _ring_around_a_cap(torch.Generator().manual_seed(12))
    masks = central_components(points, candidates=2)
    assert masks[0, 0, :200].float().mean() > 0.95 and not masks[0, 0, 200:].any()
    assert masks[0, 1, 200:].sum() > 400 and not masks[0, 1, :200].any()  # (most of) the ring
    naive = central_component_naive(points)  # every point in the graph (no subset): the same choice
    assert naive[0, :200].float().mean() > 0.95 and not naive[0, 200:].any()


def _blob(generator, count: int, x: float, z: float = 1.0, sigma: float = 0.01) -> torch.Tensor:
    return torch.randn(1, count, 3, generator=generator, dtype=torch.float64) * sigma + torch.tensor([x, 0.0, z])


def test_breadth_first_search_agrees_whatever_the_point_order(clutter):
    """The crops' own order puts the fruit first; shuffled, a search that started from only some points (or a
    propagation that stopped early) would label the fruit wrongly."""
    _, batch = clutter
    order = torch.randperm(batch["points"].shape[1], generator=torch.Generator().manual_seed(4))
    points, mask = batch["points"][:, order], batch["mask"][:, order]
    fast = central_component(points, mask, max_points=1024)
    assert torch.equal(fast, central_component_naive(points, mask))
    assert torch.equal(fast, central_component(batch["points"], batch["mask"], max_points=1024)[:, order])


def test_tiny_crops_fewer_points_than_neighbours_or_candidates():
    corners = torch.tensor([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=torch.float64)
    small = (corners * 0.002 + torch.tensor([0.0, 0.0, 1.0])).unsqueeze(0)  # a 2 mm cube: 8 < 12 neighbours
    assert central_component(small).all()  # the cube's diagonal (√3 · 2 mm) is within 3 spacings: one component
    two = small[:, :2]
    masks = central_components(two, candidates=3)
    assert masks.shape == (1, 3, 2) and masks[0, 0].all() and not masks[0, 1:].any()


def test_non_finite_points_never_join_a_component():
    generator = torch.Generator().manual_seed(6)
    points = _blob(generator, 60, 0.0)
    points[0, [3, 17, 40]] = float("nan")
    points[0, 41, 2] = float("inf")
    kept = central_component(points)  # no mask: finiteness alone decides
    assert not kept[0, [3, 17, 40, 41]].any() and kept[0].sum() == 56


def test_the_biggest_component_when_none_comes_near_the_centre():
    generator = torch.Generator().manual_seed(7)
    points = torch.cat([_blob(generator, 150, 0.2), _blob(generator, 250, -0.2)], dim=1)  # nothing in the middle
    kept = central_component(points)
    assert kept[0, 150:].float().mean() > 0.95 and not kept[0, :150].any()


def test_a_few_far_speckles_do_not_widen_the_window_onto_a_side_blob():
    """3 % of the points far to one side lie beyond the 95 % quantile: the window keeps its width and the bigger
    blob at the side stays outside it (a window from the full range would take it in and pick it)."""
    generator = torch.Generator().manual_seed(8)
    fruit, left, right = _blob(generator, 200, 0.0), _blob(generator, 300, -0.1), _blob(generator, 300, 0.1)
    speckles = torch.rand(1, 25, 3, generator=generator, dtype=torch.float64) * 0.05 + torch.tensor([3.0, 0.0, 1.0])
    kept = central_component(torch.cat([fruit, left, right, speckles], dim=1))
    assert kept[0, :200].float().mean() > 0.9 and not kept[0, 200:].any()


def test_the_default_window_of_every_entry_point_prefers_the_central_fruit():
    generator = torch.Generator().manual_seed(9)
    points = torch.cat([_blob(generator, 200, 0.0), _blob(generator, 300, 0.1), _blob(generator, 300, -0.1)], dim=1)
    for kept in (central_component(points), central_component_naive(points), central_components(points)[:, 0]):
        assert kept[0, :200].float().mean() > 0.9 and not kept[0, 200:].any()


def test_large_crops_never_build_a_distance_matrix_beyond_max_points(monkeypatch):
    from greenhouse_vision.models.fitter import segment

    widths = []
    link = segment._link_radius_sq
    monkeypatch.setattr(
        segment, "_link_radius_sq", lambda points, *rest: widths.append(len(points)) or link(points, *rest)
    )
    generator = torch.Generator().manual_seed(10)
    points = torch.cat([_blob(generator, 600, 0.0), _blob(generator, 300, 0.1)], dim=1)
    central_component(points, max_points=128)
    assert widths == [128]  # the kNN graph of the 128-point subset only, not of all 900 points


def test_a_one_point_crop_is_its_own_component():
    point = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64)
    assert central_component(point).tolist() == [[True]]
    masks = central_components(point, candidates=4)
    assert masks.shape == (1, 4, 1) and masks[0, 0].all() and not masks[0, 1:].any()


def test_the_window_is_lateral_in_both_directions():
    generator = torch.Generator().manual_seed(11)
    blob = lambda count, y: _blob(generator, count, 0.0) + torch.tensor([0.0, y, 0.0])
    points = torch.cat([blob(200, 0.0), blob(300, 0.1), blob(300, -0.1)], dim=1)  # neighbours above and below
    kept = central_component(points)
    assert kept[0, :200].float().mean() > 0.9 and not kept[0, 200:].any()


def test_a_batch_without_a_mask_segments_each_crop():
    generator = torch.Generator().manual_seed(12)
    points = torch.cat([_blob(generator, 100, 0.0), _blob(generator, 100, 0.0)], dim=0)  # (2, 100, 3)
    kept = central_component(points)
    assert kept.shape == (2, 100) and kept.float().mean() > 0.9


def test_a_point_beyond_the_link_radius_of_the_subset_stays_out():
    generator = torch.Generator().manual_seed(13)
    fruit = _blob(generator, 600, 0.0)
    # 7 cm in front, between the fruit's first points: some are not in the even subset, and their nearest subset
    # point is the fruit's — too far to join it
    stray = torch.tensor([[[0.0, 0.0, 0.93], [0.03, 0.0, 0.93], [-0.03, 0.0, 0.93]]], dtype=torch.float64)
    points = torch.cat([fruit[:, :1], stray, fruit[:, 1:]], dim=1)
    kept = central_component(points, max_points=128)
    assert not kept[0, 1:4].any() and kept[0, 4:].float().mean() > 0.9


def _grid(xs, ys, z: float) -> torch.Tensor:
    x, y = torch.meshgrid(torch.tensor(xs), torch.tensor(ys), indexing="ij")
    return torch.stack([x.flatten(), y.flatten(), torch.full((x.numel(),), z)], -1).double()


def test_components_with_as_many_central_points_come_bigger_first_in_either_order():
    """Two 1 cm grids one behind the other hold the same 33 points of the central window; the one behind has wings
    beyond it (135 points against 55): it comes first whichever is listed first."""

    ys = [j * 0.01 for j in range(-2, 3)]
    front = _grid([i * 0.01 for i in range(-5, 6)], ys, 1.0)
    wings = [i * 0.01 for i in range(6, 14)]
    back = torch.cat(
        [_grid([i * 0.01 for i in range(-5, 6)], ys, 1.2), _grid(wings, ys, 1.2), _grid([-w for w in wings], ys, 1.2)]
    )
    for first, second in ((front, back), (back, front)):
        points = torch.cat([first, second])[None]
        is_back = torch.zeros(points.shape[1], dtype=torch.bool)
        is_back[len(first) :] = first is front
        is_back[: len(first)] = first is back
        masks = central_components(points, candidates=2)[0]
        assert torch.equal(masks[0], is_back) and torch.equal(masks[1], ~is_back)


def even_subset_naive(mask, max_points):
    """Loop reference for `even_subset`: every ⌈n / max_points⌉-th valid point of each row."""
    out = torch.zeros_like(mask)
    for b in range(mask.shape[0]):
        valid = torch.nonzero(mask[b]).flatten().tolist()
        step = max(1, -(-len(valid) // max_points))
        out[b, valid[::step]] = True
    return out


@pytest.mark.parametrize("max_points", [1, 7, 64, 1000])
def test_even_subset_matches_its_naive_twin(max_points):
    mask = torch.rand(4, 300, generator=torch.Generator().manual_seed(2)) < 0.7
    mask[3] = False
    got = even_subset(mask, max_points)
    assert torch.equal(got, even_subset_naive(mask, max_points))
    assert (got <= mask).all() and (got.sum(1) <= max_points).all() and got[3].sum() == 0
    if max_points >= 300:
        assert torch.equal(got, mask)  # nothing to thin


def test_even_subset_at_an_exact_multiple():
    mask = torch.ones(1, 512, dtype=torch.bool)
    for reference in (even_subset, even_subset_naive):
        thin = reference(mask, 256)
        assert int(thin.sum()) == 256 and bool(thin[0, ::2].all())  # every second point: step 2, not 3
    odd = torch.ones(1, 513, dtype=torch.bool)
    assert int(even_subset(odd, 256).sum()) == 171 == int(even_subset_naive(odd, 256).sum())  # step ⌈513 / 256⌉ = 3

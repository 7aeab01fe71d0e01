import pytest
import torch

from greenhouse_vision.models.ops import (
    ball_query,
    ball_query_naive,
    dense_points,
    dense_points_naive,
    farthest_point_sample,
    farthest_point_sample_naive,
    gather_points,
    knn_query,
    knn_query_naive,
    square_distance,
)


def _clouds(batch=3, count=40, seed=0):
    generator = torch.Generator().manual_seed(seed)
    points = torch.randn(batch, count, 3, generator=generator, dtype=torch.float64)
    mask = torch.rand(batch, count, generator=generator) > 0.3
    mask[:, 0] = True
    return points, mask


@pytest.mark.parametrize("num_samples", [1, 8, 30])
def test_fps_matches_naive(num_samples):
    points, mask = _clouds()
    assert torch.equal(farthest_point_sample(points, num_samples), farthest_point_sample_naive(points, num_samples))
    masked = farthest_point_sample(points, num_samples, mask)
    assert torch.equal(masked, farthest_point_sample_naive(points, num_samples, mask))
    assert bool(mask.gather(1, masked).all()), "padding must never be sampled"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fps_distances_are_the_samples_square_distances_to_the_bit(dtype):
    """The sampling returns each sample's squared distances, which it computes on its way; they equal
    `square_distance` of the samples exactly, and a ball query reading them groups exactly as one computing
    them (the network's set abstraction passes them on)."""
    points, mask = _clouds(batch=3, count=60, seed=4)
    points = points.to(dtype)
    for m in (None, mask):
        index, distances = farthest_point_sample(points, 12, m, distances=True)
        assert torch.equal(index, farthest_point_sample(points, 12, m))
        queries = gather_points(points, index)
        assert torch.equal(distances, square_distance(queries, points))
        for k in (1, 7, 80):
            assert torch.equal(
                ball_query(points, queries, 0.9, k, m, distances), ball_query(points, queries, 0.9, k, m)
            )
    _, one = farthest_point_sample(points, 1, mask, distances=True)
    assert one.shape == (3, 1, 60)


def test_fps_breaks_ties_towards_the_lower_index_like_its_reference():
    """Cube corners: every corner is as far from the centroid as the others (and the later picks tie too)."""
    corners = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    points = torch.stack([corners, 0.02 * corners[[3, 6, 0, 5, 1, 7, 2, 4]] + 0.5]).double()  # batch of 2, in metres
    fast, naive = farthest_point_sample(points, 8), farthest_point_sample_naive(points, 8)
    assert torch.equal(fast, naive) and fast[:, 0].tolist() == [0, 0]
    assert fast[0, 1].item() == 7  # the opposite corner


def test_fps_samples_are_distinct_and_spread():
    points, _ = _clouds(batch=1, count=200)
    index = farthest_point_sample(points, 20)[0]
    assert len(set(index.tolist())) == 20
    # Farthest-point samples cover the cloud better than the first 20 points do.
    chosen = points[0, index]
    spread = torch.cdist(chosen, chosen).masked_fill(torch.eye(20, dtype=torch.bool), float("inf")).min()
    first = points[0, :20]
    baseline = torch.cdist(first, first).masked_fill(torch.eye(20, dtype=torch.bool), float("inf")).min()
    assert spread > baseline


def test_fps_repeats_when_too_few_points():
    points, mask = _clouds(batch=2, count=12)
    index = farthest_point_sample(points, 32, mask)
    for b in range(2):
        valid = set(torch.nonzero(mask[b]).flatten().tolist())
        assert set(index[b].tolist()) == valid  # every valid point once, then repeats of valid points only
        assert len(set(index[b, : len(valid)].tolist())) == len(valid)


def test_fps_is_order_invariant():
    points, _ = _clouds(batch=1, count=50)
    permutation = torch.randperm(50, generator=torch.Generator().manual_seed(3))
    a = points[0, farthest_point_sample(points, 10)[0]]
    b = points[0, permutation][farthest_point_sample(points[:, permutation], 10)[0]]
    assert torch.equal(a, b)


@pytest.mark.parametrize("k", [1, 5, 64])  # 64 exceeds the point count
def test_ball_query_and_knn_match_naive(k):
    points, mask = _clouds()
    queries = gather_points(points, farthest_point_sample(points, 6, mask))
    for m in (None, mask):
        assert torch.equal(ball_query(points, queries, 0.8, k, m), ball_query_naive(points, queries, 0.8, k, m))
        assert torch.equal(knn_query(points, queries, k, m), knn_query_naive(points, queries, k, m))


def test_ball_query_stays_inside_radius_and_mask():
    points, mask = _clouds(batch=2, count=100)
    queries = gather_points(points, farthest_point_sample(points, 10, mask))
    index = ball_query(points, queries, 0.5, 16, mask)
    grouped = gather_points(points, index)
    assert bool((grouped - queries.unsqueeze(2)).norm(dim=-1).le(0.5 + 1e-12).all())
    assert bool(torch.gather(mask, 1, index.flatten(1)).all())


def test_a_query_with_no_point_in_its_ball_gets_its_nearest_point():
    points, mask = _clouds(batch=2, count=30)
    queries = torch.tensor([[[9.0, 9.0, 9.0], [0.0, 0.0, 0.0]], [[-9.0, 0.0, 0.0], [0.0, 9.0, 0.0]]]).double()
    got = ball_query(points, queries, 0.5, 4, mask)
    assert torch.equal(got, ball_query_naive(points, queries, 0.5, 4, mask))
    far = torch.where(mask[0], (points[0] - queries[0, 0]).norm(dim=-1), torch.inf).argmin()
    assert got[0, 0].tolist() == [int(far)] * 4


def test_dense_points_of_a_dense_patch_in_metres_match_the_reference():
    """160 points ~1 mm apart on a 3 mm sphere 0.8 m away and 10 strays, float32 as crops come: the duplicate
    tolerance (1e-3 × the RMS radius, a few µm) must not swallow real neighbours."""
    generator = torch.Generator().manual_seed(4)
    directions = torch.nn.functional.normalize(torch.randn(1, 160, 3, generator=generator), dim=-1)
    radius = 0.003 + 5e-5 * torch.randn(1, 160, 1, generator=generator)
    centre = torch.tensor([0.05, -0.02, 0.8])
    cloud = torch.cat([centre + directions * radius, centre + 0.01 * torch.randn(1, 10, 3, generator=generator)], 1)
    dense = dense_points(cloud, k=4)
    assert torch.equal(dense, dense_points_naive(cloud, k=4))
    assert dense[0, :160].float().mean() > 0.9 and dense[0, 160:].float().mean() < 0.5


def test_dense_points_where_half_the_surface_is_sampled_in_pairs_1_mm_apart():
    """60 pairs of points 1 mm apart and 60 single points on a 3 cm fruit 0.8 m away, float32, k = 1: the pairs'
    nearest neighbours are real (far above the duplicate tolerance), so the single points are the sparse ones."""
    generator = torch.Generator().manual_seed(5)
    base = torch.tensor([0.05, -0.02, 0.8]) + 0.03 * torch.nn.functional.normalize(
        torch.randn(1, 120, 3, generator=generator), dim=-1
    )
    offsets = 1e-3 * torch.nn.functional.normalize(torch.randn(1, 60, 3, generator=generator), dim=-1)
    cloud = torch.cat([base, base[:, :60] + offsets], dim=1)
    dense = dense_points(cloud, k=1)
    assert torch.equal(dense, dense_points_naive(cloud, k=1))
    assert bool(dense[0, :60].all() and dense[0, 120:].all()) and dense[0, 60:120].float().mean() < 0.4


def test_gather_points_shape_and_values():
    values = torch.arange(24.0).view(2, 4, 3)
    index = torch.tensor([[[3, 0]], [[1, 1]]])
    out = gather_points(values, index)
    assert out.shape == (2, 1, 2, 3)
    assert torch.equal(out[0, 0, 0], values[0, 3]) and torch.equal(out[1, 0, 1], values[1, 1])


@pytest.mark.parametrize("k, ratio", [(1, 1.0), (4, 2.0), (8, 1.5)])
def test_dense_points_match_naive(k, ratio):
    points, mask = _clouds()
    assert torch.equal(dense_points(points, k, ratio), dense_points_naive(points, k, ratio))
    masked = dense_points(points, k, ratio, mask)
    assert torch.equal(masked, dense_points_naive(points, k, ratio, mask))
    assert not bool(masked[~mask].any()), "padding is never dense"


def test_dense_points_drop_isolated_points_and_keep_small_clouds():
    generator = torch.Generator().manual_seed(1)
    direction = torch.randn(1, 200, 3, generator=generator, dtype=torch.float64)
    sphere = 0.03 * direction / direction.norm(dim=-1, keepdim=True)  # a dense surface
    away = torch.randn(1, 20, 3, generator=generator, dtype=torch.float64)  # 6-10 cm from the centre
    outliers = away / away.norm(dim=-1, keepdim=True) * (0.06 + 0.04 * torch.rand(1, 20, 1, generator=generator))
    dense = dense_points(torch.cat([sphere, outliers], dim=1))
    assert bool(dense[0, :200].float().mean() > 0.95) and not bool(dense[0, 200:].any())
    cloud = torch.cat([sphere, outliers], dim=1)
    # copies 1 µm off (resampling repeats after jitter / float rounding), far below the duplicate tolerance
    copies = cloud[:, torch.randint(220, (150,), generator=generator)] + 1e-6
    repeats = torch.cat([cloud, copies], dim=1)
    for k in (1, 8):  # at k = 1 a copied outlier would otherwise be its own copy's dense neighbour
        alone = dense_points(cloud, k=k)
        assert torch.equal(dense_points(repeats, k=k)[:, :220], alone), "copies are not neighbours of their point"
    small = torch.cat([cloud[:, :50], cloud[:, 200:208], cloud[:, [0, 3, 201, 205]] + 1e-6], dim=1)  # with copies
    assert torch.equal(dense_points_naive(small, k=1), dense_points(small, k=1)), "the reference skips copies too"
    assert torch.equal(dense_points_naive(small), dense_points(small)), "both default to k = 8, ratio = 2"
    few = torch.randn(2, 6, 3, generator=generator)
    mask = torch.tensor([[True] * 6, [True, True] + [False] * 4])
    assert torch.equal(dense_points(few, k=8, mask=mask), mask), "clouds of ≤ k points keep every valid point"


def test_bad_arguments():
    points, mask = _clouds()
    with pytest.raises(ValueError, match="num_samples"):
        farthest_point_sample(points, 0)
    for radius in (0.0, -0.5):
        with pytest.raises(ValueError, match="radius must be > 0"):
            ball_query(points, points[:, :2], radius, 4)
    with pytest.raises(ValueError, match="k must"):
        knn_query(points, points[:, :2], 0)
    with pytest.raises(ValueError, match=r"mask must have shape \(3, 40\), got \(3, 5\)"):
        farthest_point_sample(points, 4, mask[:, :5])
    with pytest.raises(ValueError, match="ratio"):
        dense_points(points, ratio=0.9)

import pytest
import torch

from greenhouse_vision.models.ops import sample_in_ellipsoid, sample_subsets, sample_subsets_naive
from tests.conftest import random_ellipsoids


def test_subsets_are_distinct_valid_and_seeded():
    mask = torch.zeros(3, 40, dtype=torch.bool)
    mask[0, :40] = True
    mask[1, ::3] = True  # 14 valid points
    mask[2, 5:14] = True  # exactly 9
    a = sample_subsets(mask, 500, 9, torch.Generator().manual_seed(0))
    b = sample_subsets(mask, 500, 9, torch.Generator().manual_seed(0))
    assert a.shape == (3, 500, 9) and torch.equal(a, b)
    assert mask.gather(1, a.view(3, -1)).all()
    sorted_indices = a.sort(-1).values
    assert (sorted_indices[..., 1:] != sorted_indices[..., :-1]).all()


def test_subsets_uniform_like_naive():
    # Inclusion frequency of every valid point ≈ K / m, as for the randperm reference.
    mask = torch.ones(1, 20, dtype=torch.bool)
    fast = sample_subsets(mask, 20000, 9, torch.Generator().manual_seed(1))
    naive = sample_subsets_naive(mask, 2000, 9, torch.Generator().manual_seed(1))
    for subsets in (fast, naive):
        frequency = torch.bincount(subsets.flatten(), minlength=20).double() / subsets.shape[1]
        assert (frequency - 9 / 20).abs().max() < 0.05


def test_samples_inside_ellipsoid(generator):
    center, semiaxes, rotation = random_ellipsoids(4, 3, generator)
    samples = sample_in_ellipsoid(center, semiaxes, rotation, 1000, generator)
    local = ((samples - center[:, None]) @ rotation) / semiaxes[:, None]
    radius = local.norm(dim=-1)
    assert (radius <= 1 + 1e-9).all()
    # Uniform in volume: the fraction inside half the radius is 1/8.
    assert abs(float((radius < 0.5).double().mean()) - 0.125) < 0.02


def test_per_cloud_seeds_are_checked_and_make_each_cloud_its_own():
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, 20:] = False
    seeded = sample_subsets(mask, 50, 9, seeds=torch.tensor([7, 8]))
    alone = sample_subsets(mask[1:], 50, 9, seeds=torch.tensor([8]))
    assert torch.equal(seeded[1], alone[0])  # the second cloud's subsets depend on its seed and points only
    assert bool((seeded[1] < 20).all()) and not torch.equal(
        seeded[0], sample_subsets(mask[:1], 50, 9, seeds=torch.tensor([8]))[0]
    )
    for wrong in (torch.tensor([7]), torch.tensor([7, 8, 9]), torch.tensor([[7, 8]])):
        with pytest.raises(ValueError, match=r"seeds must have shape \(2,\), one per cloud"):
            sample_subsets(mask, 5, 9, seeds=wrong)


def test_subsets_are_uniform_and_stay_on_valid_points():
    # 9 of 10 points: the one left out must be uniform over the 10 (Floyd's algorithm draws from [0, upper])
    mask = torch.ones(1, 10, dtype=torch.bool)
    subsets = sample_subsets(mask, 20000, 9, torch.Generator().manual_seed(1))[0]
    counts = torch.bincount(subsets.flatten(), minlength=10).double() / 20000
    assert torch.allclose(counts, torch.full((10,), 0.9, dtype=torch.float64), atol=0.01)
    # fewer valid points than the subset size: repeated indices, but only ever valid ones; an empty cloud: index 0
    few = torch.zeros(2, 12, dtype=torch.bool)
    few[0, 3:8] = True
    picked = sample_subsets(few, 100, 9, torch.Generator().manual_seed(2))
    assert bool(((picked[0] >= 3) & (picked[0] < 8)).all())
    assert set(picked[0].flatten().tolist()) == {3, 4, 5, 6, 7} and bool((picked[1] == 0).all())

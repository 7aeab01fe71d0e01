import logging

import numpy as np
import pytest
import torch

from greenhouse_vision.datasets.crops import Crop
from greenhouse_vision.datasets.synthetic import DomainRandomisation, randomised_crop
from greenhouse_vision.datasets.volume import Augment, PointCloudSet, check_crops, resample_indices, split_crops
from greenhouse_vision.preprocess import resample_points


def _crop(count=50, volume=1e-4, name="a", seed=0):
    points = np.random.default_rng(seed).normal(size=(count, 3)) * 0.02 + [0.0, 0.0, 1.0]
    return Crop(points=points, volume=volume, semiaxes=np.array([0.02, 0.03, 0.025]), object_id=name, path=name)


def test_resample_indices():
    subset = resample_indices(100, 30, torch.Generator().manual_seed(0))
    assert len(set(subset.tolist())) == 30
    grown = resample_indices(10, 25, torch.Generator().manual_seed(0))
    assert len(grown) == 25 and set(grown[:10].tolist()) == set(range(10)) and int(grown.max()) < 10
    with pytest.raises(ValueError, match="valid: 'random', 'even'"):
        resample_indices(10, 25, repeat="tile")


@pytest.mark.parametrize("count", [9, 100, 511, 512, 700])
def test_even_resampling_matches_the_runtime(count):
    """Evaluation (torch) and the ONNX runtime (numpy) resample a crop the same way."""
    points = np.random.default_rng(count).normal(size=(count, 3)).astype(np.float32)
    indices = resample_indices(count, 512, torch.Generator().manual_seed(0), repeat="even")
    if count <= 512:  # every point, each ⌊512 / count⌋ or ⌈512 / count⌉ times, in the crop's order
        np.testing.assert_array_equal(resample_points(points, 512, np.random.default_rng(0)), points[indices])
        repeats = np.bincount(indices.numpy(), minlength=count)
        assert repeats.min() == 512 // count and repeats.max() == -(-512 // count)
        assert (np.diff(indices.numpy()) >= 0).all()
    else:  # a random subset of distinct points on both sides
        assert len(set(indices.tolist())) == 512
        assert len(np.unique(resample_points(points, 512, np.random.default_rng(0)), axis=0)) == 512


def test_point_cloud_set_items_and_determinism():
    crops = [_crop(40, seed=0), _crop(900, seed=1)]
    dataset = PointCloudSet(crops, num_points=128, seed=5)
    item = dataset[1]
    assert item["points"].shape == (128, 3) and item["points"].dtype == torch.float32
    assert bool(item["mask"].all())
    assert torch.equal(item["semiaxes"], torch.tensor([0.03, 0.025, 0.02]))  # sorted descending
    assert torch.equal(dataset[1]["points"], item["points"]), "evaluation items are fixed"
    assert torch.isclose(item["volume"], torch.tensor(1e-4))


def test_mask_padding_keeps_every_point_once_as_inference_feeds_the_hybrid():
    from greenhouse_vision.preprocess import pad_crops

    crops = [_crop(40, seed=0), _crop(900, seed=1)]
    crops[0].colors = np.full((40, 3), 255, dtype=np.uint8)
    crops[1].colors = np.zeros((900, 3), dtype=np.uint8)
    evaluation = PointCloudSet(crops, num_points=128, seed=5, padding="mask", colors=True)
    small, large = evaluation[0], evaluation[1]
    assert small["points"].shape == (128, 3) and int(small["mask"].sum()) == 40 and bool(small["mask"][:40].all())
    torch.testing.assert_close(small["points"][:40].double(), torch.as_tensor(crops[0].points))  # in order, once
    assert bool((small["points"][40:] == 0).all()) and bool((small["colors"][40:] == 0).all())
    assert bool((small["colors"][:40] == 1).all())
    assert bool(large["mask"].all()) and len(torch.unique(large["points"], dim=0)) == 128  # a subset, no repeats
    # what inference gives the model: the same points, the same mask
    points, mask = pad_crops([crops[0].points], 128, np.random.default_rng(0), "mask")
    assert points.shape == (1, 40, 3) and bool(mask.all())  # (inference pads to the batch's widest crop)
    np.testing.assert_allclose(points[0], small["points"][:40].numpy(), rtol=0, atol=1e-7)
    augmented = PointCloudSet(crops, 128, Augment(rotate_deg=0, jitter_m=0.0), padding="mask")[0]
    assert int(augmented["mask"].sum()) == 40 and bool((augmented["points"][40:] == 0).all())
    got = augmented["points"][:40].double().numpy()
    order = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    np.testing.assert_allclose(order(got), order(np.asarray(crops[0].points)), atol=1e-6)  # each point once
    assert not np.allclose(got, crops[0].points, atol=1e-6)  # shuffled: training draws its own order
    repeated = PointCloudSet(crops, 128, seed=5)[0]  # the regressor's default: repeats fill the crop
    assert bool(repeated["mask"].all())
    with pytest.raises(ValueError, match="valid: 'repeat', 'mask'"):
        PointCloudSet(crops, 128, padding="zeros")


def test_augmentation_keeps_depth_and_scales_volume():
    crop = _crop(64)
    rotated = PointCloudSet([crop], 64, Augment(rotate_deg=180, jitter_m=0.0))[0]["points"].double()
    original = torch.as_tensor(crop.points)
    # A roll about the optical axis keeps every point's depth and distance from the axis.
    assert torch.allclose(rotated[:, 2].sort().values, original[:, 2].sort().values, atol=1e-6)
    assert torch.allclose(
        rotated[:, :2].norm(dim=1).sort().values, original[:, :2].norm(dim=1).sort().values, atol=1e-6
    )
    scaled = PointCloudSet([crop], 64, Augment(rotate_deg=0, jitter_m=0.0, scale=(2.0, 2.0)))[0]
    assert torch.isclose(scaled["volume"], torch.tensor(8e-4))
    assert torch.allclose(scaled["semiaxes"], torch.tensor([0.06, 0.05, 0.04]))


def test_check_crops_skips_counts_and_strict(caplog):
    bad_nan = _crop(20, name="nan.npz")
    bad_nan.points[3] = np.nan
    few = _crop(5, name="few.npz")
    with caplog.at_level(logging.WARNING):
        kept = check_crops([_crop(), bad_nan, few])
    assert len(kept) == 1 and "skipped 2 of 3 crops" in caplog.text
    with pytest.raises(ValueError, match="nan.npz"):
        check_crops([bad_nan], strict=True)
    with pytest.raises(ValueError, match="few.npz.*fewer than 9"):
        check_crops([few], strict=True)
    unlabelled = _crop(name="nolabel.npz")
    unlabelled.volume = None
    with pytest.raises(ValueError, match="nolabel.npz.*volume"):
        check_crops([unlabelled])
    assert check_crops([unlabelled], require_volume=False) == [unlabelled]


def test_split_crops_keeps_objects_together_and_is_deterministic():
    crops = [_crop(name=f"fruit{i % 20}", seed=i) for i in range(100)]  # 20 fruits, 5 frames each
    parts = split_crops(crops, (0.6, 0.2, 0.2), seed=3)
    assert sum(map(len, parts)) == 100
    owners = [{c.object_id for c in part} for part in parts]
    assert not (owners[0] & owners[1]) and not (owners[0] & owners[2]) and not (owners[1] & owners[2])
    again = split_crops(crops, (0.6, 0.2, 0.2), seed=3)
    assert [[c.path for c in p] for p in parts] == [[c.path for c in p] for p in again]
    with pytest.raises(ValueError, match="fractions"):
        split_crops(crops, (0.0, 0.0))


def test_randomised_crops_are_seeded_and_disjoint():
    r = DomainRandomisation()
    a, b = randomised_crop(r, 100, 7), randomised_crop(r, 100, 7)
    assert np.array_equal(a.points, b.points) and a.volume == b.volume
    c = randomised_crop(r, 101, 7)
    assert a.volume != c.volume
    sizes = [len(randomised_crop(r, 100, i).points) for i in range(20)]
    assert min(sizes) >= 1 and max(sizes) <= 800 and len(set(sizes)) > 5  # the point budget varies
    with pytest.raises(ValueError, match="unknown fruits"):
        DomainRandomisation(fruits=("banana",))
    with pytest.raises(ValueError, match="max_points"):
        DomainRandomisation(max_points=(3, 10))
    with pytest.raises(ValueError, match="outlier_depth"):
        DomainRandomisation(outlier_depth=(0.0, 0.1))
    with pytest.raises(ValueError, match="no_outliers"):
        DomainRandomisation(no_outliers=1.5)


def test_randomised_outliers_are_sometimes_absent_and_never_sized_by_the_fruit():
    crops = [randomised_crop(DomainRandomisation(background=0, leaf=0, neighbour=0), 100, i) for i in range(60)]
    clean = [c for c in crops if c.inlier.all()]
    assert 4 <= len(clean) <= 24  # no_outliers = 0.2 (all other clutter off)
    ratio = []
    for c in crops:
        if (~c.inlier).sum() >= 10:
            spread = np.abs(c.points[~c.inlier, 2] - c.center[2]).max()
            ratio.append(spread / c.semiaxes.max())
    assert max(ratio) > 4.5, "outlier depth ranges are drawn in metres, not as a multiple of the fruit (3 ×)"

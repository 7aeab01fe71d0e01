import pytest
import torch

from greenhouse_vision.models.ops import ellipsoid_iou, ellipsoid_iou_grid
from tests.conftest import random_ellipsoids


def _eye(batch, dim):
    return torch.eye(dim, dtype=torch.float64).expand(batch, dim, dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_iou_identical_and_disjoint(dim, generator):
    center, semiaxes, rotation = random_ellipsoids(6, dim, generator)
    iou, stderr = ellipsoid_iou(center, semiaxes, rotation, center, semiaxes, rotation, generator=generator)
    torch.testing.assert_close(iou, torch.ones(6, dtype=torch.float64))
    far = center + 1.0
    iou, _ = ellipsoid_iou(center, semiaxes, rotation, far, semiaxes, rotation, generator=generator)
    assert (iou == 0).all()


@pytest.mark.parametrize("dim", [2, 3])
def test_concentric_spheres(dim, generator):
    center = torch.zeros(3, dim, dtype=torch.float64)
    r1 = torch.tensor([0.5, 0.8, 0.3], dtype=torch.float64)
    r2 = torch.ones(3, dtype=torch.float64)
    iou, stderr = ellipsoid_iou(
        center,
        r1[:, None].expand(-1, dim),
        _eye(3, dim),
        center,
        r2[:, None].expand(-1, dim),
        _eye(3, dim),
        generator=generator,
    )
    expected = (r1 / r2) ** dim
    assert ((iou - expected).abs() <= 4 * stderr + 1e-9).all()
    assert ((iou - expected).abs() < 0.01).all()


@pytest.mark.parametrize("dim", [2, 3])
def test_iou_matches_fine_grid(dim):
    generator = torch.Generator().manual_seed(7)
    center1, semiaxes1, rotation1 = random_ellipsoids(5, dim, generator)
    center2, semiaxes2, rotation2 = random_ellipsoids(5, dim, generator)
    center2 = center1 + 0.3 * (center2 - center1)  # make them overlap partially
    iou, stderr = ellipsoid_iou(center1, semiaxes1, rotation1, center2, semiaxes2, rotation2, generator=generator)
    for i in range(5):
        grid = ellipsoid_iou_grid(
            center1[i],
            semiaxes1[i],
            rotation1[i],
            center2[i],
            semiaxes2[i],
            rotation2[i],
            resolution=600 if dim == 2 else 150,
        )
        assert abs(float(iou[i]) - float(grid)) <= 0.01
    assert (stderr < 0.005).all()


def test_iou_seeded_and_nan_for_missing(generator):
    center, semiaxes, rotation = random_ellipsoids(3, 3, generator)
    other = center + 0.01
    a = ellipsoid_iou(center, semiaxes, rotation, other, semiaxes, rotation, generator=torch.Generator().manual_seed(3))
    b = ellipsoid_iou(center, semiaxes, rotation, other, semiaxes, rotation, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    center = center.clone()
    center[1] = float("nan")
    iou, _ = ellipsoid_iou(center, semiaxes, rotation, other, semiaxes, rotation, generator=generator)
    assert torch.isnan(iou[1]) and torch.isfinite(iou[[0, 2]]).all()
    with pytest.raises(ValueError, match="num_samples"):
        ellipsoid_iou(center, semiaxes, rotation, other, semiaxes, rotation, num_samples=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_stderr_is_the_spread_of_the_estimate(dim):
    """The reported standard error (the delta method on both conditional fractions) against the spread of the
    IoU over independent seeds, for overlaps where both fractions are strictly between 0 and 1."""
    centers = torch.tensor([[0.0] * dim, [0.4] + [0.0] * (dim - 1)], dtype=torch.float64)
    repeats, samples = 400, 300
    pairs = [
        (torch.full((dim,), 1.0), torch.full((dim,), 0.7)),
        (torch.tensor([1.2, 0.5, 0.8][:dim]), torch.full((dim,), 0.9)),
    ]
    for first, second in pairs:
        semiaxes = [first.double().expand(repeats, -1), second.double().expand(repeats, -1)]
        center1, center2 = centers[0].expand(repeats, -1), centers[1].expand(repeats, -1)
        generator = torch.Generator().manual_seed(11)
        iou, stderr = ellipsoid_iou(
            center1, semiaxes[0], _eye(repeats, dim), center2, semiaxes[1], _eye(repeats, dim), samples, generator
        )
        assert 0.2 < float(iou.mean()) < 0.9
        spread = float(iou.std())
        assert float(stderr.mean()) == pytest.approx(spread, rel=0.12)  # 400 repeats: the std is known to ~4 %
        assert float(stderr.std()) < 0.1 * float(stderr.mean())  # one pair: nearly the same error every time

import math

import pytest
import torch

from greenhouse_vision.models import build_model, list_models
from tests.conftest import random_ellipsoids, surface_points


@pytest.mark.parametrize("name", ["llsq", "direct"])
def test_lsq_known_answer(name, generator):
    center, semiaxes, rotation = random_ellipsoids(5, 3, generator)
    points = surface_points(center, semiaxes, rotation, 200, generator, cap=0.0)
    fit = build_model(name)(points)
    assert fit.found.all()
    torch.testing.assert_close(fit.semiaxes, semiaxes, rtol=1e-6, atol=0)
    torch.testing.assert_close(fit.center, center, rtol=0, atol=1e-8)
    assert fit.inliers.all()


def test_sphere_fit_known_answer(generator):
    center = torch.tensor([[0.1, 0.0, 0.9]], dtype=torch.float64)
    radius = torch.full((1, 3), 0.035, dtype=torch.float64)
    points = surface_points(center, radius, torch.eye(3, dtype=torch.float64)[None], 100, generator, cap=0.5)
    fit = build_model("sphere")(points)
    torch.testing.assert_close(fit.semiaxes, radius)
    torch.testing.assert_close(fit.volume, torch.tensor([4 / 3 * math.pi * 0.035**3], dtype=torch.float64))


def test_direct_fit_always_gives_an_ellipsoid(generator):
    # Points on a one-sheet hyperboloid: the general algebraic fit is not an ellipsoid, the direct fit is.
    theta = torch.rand(1, 300, generator=generator, dtype=torch.float64) * 2 * math.pi
    height = torch.rand(1, 300, generator=generator, dtype=torch.float64) - 0.5
    radius = (1 + height**2).sqrt()
    points = torch.stack([radius * theta.cos(), radius * theta.sin(), height], dim=-1) * 0.03
    assert bool(build_model("direct")(points).found.all())


def test_fitters_registered_and_masks_respected(generator):
    assert {"ransac", "llsq", "direct", "sphere", "soft_ransac"} <= set(list_models("fitter"))
    with pytest.raises(ValueError, match="valid models"):
        build_model("ellipsoid_magic")
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    points = surface_points(center, semiaxes, rotation, 100, generator)
    padded = torch.cat([points, torch.full((1, 20, 3), 5.0, dtype=torch.float64)], dim=1)
    mask = torch.ones(1, 120, dtype=torch.bool)
    mask[:, 100:] = False
    fit = build_model("llsq")(padded, mask)
    torch.testing.assert_close(fit.semiaxes, semiaxes, rtol=1e-6, atol=0)


@pytest.mark.parametrize(("name", "needed"), [("llsq", 9), ("direct", 9), ("sphere", 4)])
def test_a_cloud_below_the_fitters_minimum_is_not_found(name, needed, generator):
    """Nine points determine a quadric (a sphere: four); one fewer is "too few", not a fit."""
    center, semiaxes, rotation = random_ellipsoids(1, 3, generator)
    semiaxes = semiaxes[:, :1].expand(-1, 3) if name == "sphere" else semiaxes
    points = surface_points(center, semiaxes, rotation, needed, generator)
    mask = torch.ones(2, needed, dtype=torch.bool)
    mask[1, -1] = False
    fit = build_model(name)(points.expand(2, -1, -1), mask)
    assert fit.found.tolist() == [True, False] and torch.isnan(fit.volume[1])

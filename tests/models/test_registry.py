"""Every registered fitter and regressor, parametrised over the registry (a new model is tested by registering it)."""

import pytest
import torch

from greenhouse_vision.models import build_model, list_models, model_kind
from tests.conftest import random_ellipsoids, surface_points

FITTERS_3D = [name for name in list_models("fitter") if name != "ransac_ellipse"]
SMALL_REGRESSOR = {
    "stages": [[16, 0.012, 8, [8, 16]], [8, 0.03, 8, [16, 16]]],
    "global_widths": [16, 32],
    "head_widths": [16],
}


def _partial_views(device="cpu", batch=3, num_points=300):
    generator = torch.Generator().manual_seed(7)
    center, semiaxes, rotation = random_ellipsoids(batch, 3, generator)
    points = surface_points(center, semiaxes, rotation, num_points, generator, cap=0.3)
    volume = 4 / 3 * torch.pi * semiaxes.prod(-1)
    return points.to(device), volume.to(device)


def test_registry_kinds_and_did_you_mean():
    assert {"ransac", "soft_ransac", "llsq", "direct", "sphere"} <= set(list_models("fitter"))
    assert {"pointnet2_volume", "hybrid_ransac"} <= set(list_models("regressor"))
    assert all(model_kind(name) == "fitter" for name in list_models("fitter"))
    with pytest.raises(ValueError, match="did you mean 'ransac'"):
        build_model("ransca")


@pytest.mark.parametrize("name", FITTERS_3D)
def test_every_fitter_on_noiseless_partial_views(name):
    points, volume = _partial_views()
    fit = build_model(name)(points, generator=torch.Generator().manual_seed(0))
    assert fit.found.shape == (3,) and fit.volume.shape == (3,) and fit.semiaxes.shape == (3, 3)
    assert fit.found.all()
    if name == "sphere":  # a sphere cannot be these ellipsoids; its fit is only of the right order
        assert ((fit.volume / volume).log().abs() < 2).all()
    else:
        assert ((fit.volume - volume).abs() / volume).max() < 1e-3


@pytest.mark.parametrize("name", FITTERS_3D)
def test_every_fitter_survives_degenerate_clouds(name):
    planar = torch.rand(2, 50, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    planar[..., 2] = 1.0
    planar[1] = 0.5  # every point the same
    fit = build_model(name)(planar, generator=torch.Generator().manual_seed(0))
    assert not torch.isnan(fit.volume[fit.found]).any()


@pytest.mark.parametrize("name", list_models("regressor"))
def test_every_regressor_predicts_a_positive_volume_per_ragged_crop(name):
    torch.manual_seed(0)
    model = build_model(name, num_points=64, **SMALL_REGRESSOR).eval()
    points, _ = _partial_views(batch=2, num_points=64)
    mask = torch.ones(2, 64, dtype=torch.bool)
    mask[1, 40:] = False
    with torch.no_grad():
        out = model(points.float(), mask)
    assert out["volume"].shape == (2,) and (out["volume"] > 0).all() and torch.isfinite(out["volume"]).all()
    with torch.no_grad():  # the padded rows of crop 1 do not matter
        shuffled = points.float().clone()
        shuffled[1, 40:] = 5.0
        again = model(shuffled, mask)
    torch.testing.assert_close(again["volume"], out["volume"], rtol=1e-4, atol=0)


@pytest.mark.gpu
@pytest.mark.parametrize("name", FITTERS_3D)
def test_every_fitter_on_cuda_recovers_the_ellipsoid(name):
    points, volume = _partial_views("cuda")
    fit = build_model(name)(points, generator=torch.Generator("cuda").manual_seed(0))
    assert fit.volume.device.type == "cuda" and fit.found.all()
    if name != "sphere":
        assert ((fit.volume - volume).abs() / volume).max() < 1e-3


@pytest.mark.gpu
@pytest.mark.parametrize("name", list_models("regressor"))
def test_every_regressor_on_cuda_matches_cpu(name):
    torch.manual_seed(0)
    model = build_model(name, num_points=64, **SMALL_REGRESSOR).eval()
    points, _ = _partial_views(batch=2, num_points=64)
    mask = torch.ones(2, 64, dtype=torch.bool)
    with torch.no_grad():
        expected = model(points.float(), mask)["volume"]
        got = model.cuda()(points.float().cuda(), mask.cuda())["volume"].cpu()
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=0)

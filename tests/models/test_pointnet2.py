import math

import pytest
import torch

from greenhouse_vision.models import build_model, list_models
from greenhouse_vision.models.pointnet2 import PointNet2Volume


def _randomise_head(model: PointNet2Volume, seed: int = 0) -> PointNet2Volume:
    # The last layer starts at zero (every cloud predicts the prior); give it weights so outputs depend on input.
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        last = model.head[-1]
        last.weight.copy_(3.0 * torch.randn(last.weight.shape, generator=generator))
    return model.eval()


def _fruit(count: int, radius: float = 0.03, depth: float = 1.0, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    direction = torch.randn(1, count, 3, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    direction[..., 2] = -direction[..., 2].abs()  # the camera-facing half
    return radius * direction + torch.tensor([0.0, 0.0, depth])


def test_registered_and_paper_parameter_count():
    assert "pointnet2_volume" in list_models("regressor")
    model = build_model("pointnet2_volume", preset="paper")
    # Pinned: the reference thesis's regressor has 393 025 parameters; ours is within 0.04 %.
    assert sum(p.numel() for p in model.parameters()) == 392_876
    large = build_model("pointnet2_volume", preset="large")
    assert sum(p.numel() for p in large.parameters()) == 1_463_620  # "about 1.5 M"


@pytest.mark.parametrize("count", [9, 130, 830])
def test_output_shapes_no_nan(count):
    model = _randomise_head(PointNet2Volume())
    with torch.no_grad():
        out = model(torch.cat([_fruit(count), _fruit(count, seed=1)]))
    assert out["volume"].shape == (2,) and out["semiaxes"].shape == (2, 3)
    assert bool(torch.isfinite(out["volume"]).all()) and bool((out["volume"] > 0).all())


def test_untrained_model_predicts_the_prior():
    model = PointNet2Volume(volume_prior_cm3=80.0).eval()
    with torch.no_grad():
        volume = model(_fruit(100))["volume"]
    assert torch.allclose(volume, torch.tensor([80e-6]))
    # and the semi-axes of the sphere of that volume: r = (3V / 4π)^(1/3), log in cm
    with torch.no_grad():
        out = model(_fruit(100))
    radius_cm = (3 * 80.0 / (4 * math.pi)) ** (1 / 3)
    torch.testing.assert_close(out["semiaxes"], torch.full((1, 3), radius_cm * 1e-2))
    torch.testing.assert_close(out["log_semiaxes"], torch.full((1, 3), math.log(radius_cm)))
    torch.testing.assert_close(out["log_volume"], torch.tensor([math.log(80.0)]))


def test_padding_and_mask_match_unpadded():
    model = _randomise_head(PointNet2Volume())
    cloud = _fruit(70)
    padded = torch.cat([cloud, torch.full((1, 30, 3), float("nan"))], dim=1)
    mask = torch.cat([torch.ones(1, 70, dtype=torch.bool), torch.zeros(1, 30, dtype=torch.bool)], dim=1)
    with torch.no_grad():
        a = model(cloud)["volume"]
        b = model(padded, mask)["volume"]
    assert torch.allclose(a, b, rtol=1e-5)


def test_keeps_metric_scale_and_is_translation_invariant_in_xy():
    model = _randomise_head(PointNet2Volume())
    cloud = _fruit(200)
    with torch.no_grad():
        base = model(cloud)["log_volume"]
        bigger = model(torch.tensor([0.0, 0.0, 1.0]) + 1.5 * (cloud - torch.tensor([0.0, 0.0, 1.0])))["log_volume"]
        shifted = model(cloud + torch.tensor([0.2, -0.1, 0.0]))["log_volume"]
    assert float((base - bigger).abs()) > 1e-3, "size must reach the prediction"
    assert float((base - shifted).abs()) < 1e-5


def _isolated(count: int, seed: int) -> torch.Tensor:
    """Outliers 6-12 cm from the fruit's centre (at 1 m), each far from every other point."""
    generator = torch.Generator().manual_seed(seed)
    away = torch.randn(1, count, 3, generator=generator)
    radius = 0.06 + 0.06 * torch.rand(1, count, 1, generator=generator)
    return away / away.norm(dim=-1, keepdim=True) * radius + torch.tensor([0.0, 0.0, 1.0])


def test_density_filter_ignores_isolated_outliers():
    cloud = _fruit(300)
    first, second = torch.cat([cloud, _isolated(30, 1)], 1), torch.cat([cloud, _isolated(30, 2)], 1)
    filtered = _randomise_head(PointNet2Volume(density_filter=2.0))
    plain = _randomise_head(PointNet2Volume())
    with torch.no_grad():
        a, b = filtered(first)["log_volume"], filtered(second)["log_volume"]
        c, d = plain(first)["log_volume"], plain(second)["log_volume"]
    assert torch.equal(a, b), "moving isolated outliers must not change a filtered prediction"
    assert float((c - d).abs()) > 1e-3, "without the filter the outliers reach the prediction"
    with pytest.raises(ValueError, match="density_filter"):
        PointNet2Volume(density_filter=0.0)


def test_colors_and_bad_input():
    model = _randomise_head(PointNet2Volume(use_colors=True))
    cloud = _fruit(50)
    with torch.no_grad():
        out = model(cloud, colors=torch.rand(1, 50, 3))
    assert torch.isfinite(out["volume"]).all()
    with pytest.raises(ValueError, match="use_colors"):
        model(cloud)
    plain = PointNet2Volume()
    for bad in (cloud[0], cloud.unsqueeze(0), cloud[..., :2]):  # (N, 3), (1, B, N, 3), (B, N, 2)
        with pytest.raises(ValueError, match=r"points must have shape \(B, N, 3\)"):
            plain(bad)
    with pytest.raises(ValueError, match="unknown preset"):
        PointNet2Volume(preset="huge")
    for bad in ({"volume_prior_cm3": 0.0}, {"volume_prior_cm3": -0.5}, {"unit": 0.0}):
        with pytest.raises(ValueError, match="unit and volume_prior_cm3 must be > 0"):
            PointNet2Volume(**bad)
    for bad in ({"density_k": 0}, {"density_filter": 0.5}):
        with pytest.raises(ValueError, match="density_filter must be None or ≥ 1 and density_k ≥ 1"):
            PointNet2Volume(**bad)
    assert PointNet2Volume(density_filter=1.0, density_k=1).density_k == 1


def test_presets_are_shared_read_only_and_the_large_one_runs():
    from dataclasses import FrozenInstanceError

    from greenhouse_vision.models.pointnet2 import PRESETS

    with pytest.raises(FrozenInstanceError):
        PRESETS["paper"]["stages"][0].radius = 0.5  # a preset's stage cannot be changed under other models
    large = _randomise_head(PointNet2Volume(preset="large"))
    with torch.no_grad():
        out = large(torch.cat([_fruit(300), _fruit(300, radius=0.04, seed=1)]))
    assert torch.isfinite(out["volume"]).all() and out["volume"][0] != out["volume"][1]


def test_training_mode_reads_one_view_whatever_test_rotations_says():
    model = PointNet2Volume(test_rotations=4, dropout=0.0)
    torch.nn.init.normal_(model.head[-1].weight, std=0.1)
    model.train()
    clouds = torch.cat([_fruit(64), _fruit(64, radius=0.04, seed=1)])
    out = model(clouds)
    assert "log_volume_spread" not in out
    torch.testing.assert_close(out["log_volume"], model.predict(model.encode(clouds).pooled)["log_volume"])


def test_gradients_reach_every_parameter():
    model = PointNet2Volume()
    model.train()
    torch.nn.init.normal_(model.head[-1].weight, std=0.1)
    out = model(torch.cat([_fruit(64), _fruit(64, seed=1)]))
    (out["log_volume"].sum() + out["log_semiaxes"].sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def _roll(points: torch.Tensor, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return points @ torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


def test_test_rotations_average_rolled_views():
    model = _randomise_head(PointNet2Volume())
    clouds = torch.cat([_fruit(80) + torch.tensor([0.05, -0.02, 0.0]), _fruit(80, seed=1)])
    padded = torch.cat([clouds, torch.full((2, 10, 3), float("nan"))], dim=1)
    mask = torch.arange(90) < 80
    with torch.no_grad():
        views = [model(_roll(clouds, 2 * math.pi * k / 4)) for k in range(4)]
        assert not torch.allclose(views[0]["log_volume"], views[1]["log_volume"], rtol=1e-4)  # not invariant
        model.test_rotations = 4
        out = model(padded, mask.expand(2, -1))
    expected = torch.stack([v["log_volume"] for v in views]).mean(0)
    assert torch.allclose(out["log_volume"], expected, atol=1e-5)
    assert torch.allclose(out["volume"], torch.exp(expected) * 1e-6, rtol=1e-5)
    axes = torch.stack([v["log_semiaxes"] for v in views]).mean(0)
    assert torch.allclose(out["log_semiaxes"], axes, atol=1e-5)
    spread = torch.stack([v["log_volume"] for v in views]).std(0)  # the views' disagreement
    assert torch.allclose(out["log_volume_spread"], spread, atol=1e-5)
    coloured = _randomise_head(PointNet2Volume(use_colors=True, test_rotations=3))
    with torch.no_grad():  # colours roll with their points
        rolled = coloured(padded, mask.expand(2, -1), colors=torch.rand(2, 90, 3, generator=torch.Generator()))
    assert torch.isfinite(rolled["log_volume"]).all() and rolled["log_volume_spread"].shape == (2,)
    model.train()  # training sees one view (the augmentation rolls the crops)
    assert model(clouds)["log_volume"].shape == (2,)
    with pytest.raises(ValueError, match="test_rotations"):
        PointNet2Volume(test_rotations=0)


def test_each_stage_groups_offsets_in_units_of_its_ball():
    """The shared MLP reads each neighbour's offset from its centroid over the ball's radius: within [−1, 1], and
    on a 3 cm fruit some neighbour reaches near the edge of every stage's ball (12 mm, 30 mm)."""
    model = PointNet2Volume().eval()
    seen = []
    for stage in model.stages:
        stage.mlp.register_forward_pre_hook(lambda module, args: seen.append(args[0][:, :3].detach()))
    with torch.no_grad():
        model(_fruit(600))
    assert len(seen) == 2
    for offsets in seen:
        reach = offsets.norm(dim=1)  # (B, S, K) in radii
        assert float(reach.max()) <= 1 + 1e-5 and float(reach.max()) > 0.6


def test_stages_given_as_tuples_and_without_the_semiaxis_head():
    from greenhouse_vision.models.pointnet2 import StageSpec

    model = PointNet2Volume(stages=[(64, 0.015, 16, (16, 32)), (16, 0.04, 8, [32, 63])], semiaxes_head=False)
    assert [stage.spec for stage in model.stages] == [
        StageSpec(64, 0.015, 16, (16, 32)),
        StageSpec(16, 0.04, 8, (32, 63)),
    ]
    assert model.stages[0].radius == pytest.approx(0.015 / model.unit)
    with torch.no_grad():
        out = model.eval()(torch.cat([_fruit(100), _fruit(100, seed=1)]))
    assert set(out) == {"volume", "log_volume"} and out["volume"].shape == (2,)
    assert sum(p.numel() for p in PointNet2Volume(semiaxes_head=False).parameters()) == 392_876 - 3 * 201


def test_the_head_reads_the_centroids_depth_about_one_metre():
    model = PointNet2Volume().eval()
    clouds = torch.cat([_fruit(50, depth=0.45), _fruit(50, depth=1.3, seed=1)])
    encoding = model.encode(clouds)
    torch.testing.assert_close(encoding.pooled[:, -1], clouds[..., 2].mean(1) - 1.0)
    torch.testing.assert_close(encoding.centroid[:, 0], clouds.mean(1))
    without = PointNet2Volume(depth_feature=False).encode(clouds).pooled
    assert encoding.pooled.shape == (2, 512 + 1) and without.shape == (2, 512)


def test_the_uncertainty_head_adds_a_bounded_scale_and_leaves_the_volume_alone():
    from greenhouse_vision.models.pointnet2 import LOG_SCALE_MAX, LOG_SCALE_MIN, LOG_SCALE_PRIOR

    plain = _randomise_head(PointNet2Volume(test_rotations=3))
    torch.manual_seed(0)
    headed = PointNet2Volume(uncertainty_head=True, test_rotations=3)
    state = {k: v for k, v in plain.state_dict().items() if not k.startswith(f"head.{len(plain.head) - 1}.")}
    headed.load_state_dict(state, strict=False)
    scale_row = torch.randn(headed.head[-1].weight.shape[1], generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # the first four rows are the plain model's, the fifth a random scale
        headed.head[-1].weight.copy_(torch.cat([plain.head[-1].weight, 0.5 * scale_row[None]]))
        headed.head[-1].bias.copy_(torch.cat([plain.head[-1].bias, torch.tensor([0.3])]))
    headed.eval()
    assert sum(p.numel() for p in headed.parameters()) == sum(p.numel() for p in plain.parameters()) + 201
    clouds = torch.cat([_fruit(80), _fruit(80, radius=0.04, seed=1), _fruit(80, depth=0.5, seed=2)])
    with torch.no_grad():
        want, out = plain(clouds), headed(clouds)
        hidden = [headed.head[:-1](headed.encode(_roll(clouds, 2 * math.pi * k / 3)).pooled) for k in range(3)]
    for key in ("log_volume", "volume", "log_semiaxes", "semiaxes", "log_volume_spread"):
        torch.testing.assert_close(out[key], want[key])
    raw = torch.stack([h @ (0.5 * scale_row) + 0.3 for h in hidden]).mean(0)  # the views' mean log scale
    torch.testing.assert_close(out["log_volume_scale"], (raw + LOG_SCALE_PRIOR).clamp(LOG_SCALE_MIN, LOG_SCALE_MAX))
    assert "log_volume_scale" not in want
    with torch.no_grad():  # bounded both ways, and at the prior (a 10 % error) when untrained
        headed.head[-1].bias[-1] = 50.0
        assert torch.allclose(headed(clouds)["log_volume_scale"], torch.tensor(math.log(5.0)))
        headed.head[-1].bias[-1] = -50.0
        assert torch.allclose(headed(clouds)["log_volume_scale"], torch.tensor(math.log(1e-3)))
    fresh = PointNet2Volume(uncertainty_head=True, semiaxes_head=False).eval()
    with torch.no_grad():
        untrained = fresh(clouds)
    assert "semiaxes" not in untrained
    torch.testing.assert_close(untrained["log_volume_scale"], torch.full((3,), math.log(0.1)))


def test_rolls_share_one_sampling_and_grouping(monkeypatch):
    """K test-time rolls cost one farthest-point sampling and one ball query per stage, not K: a roll keeps every
    distance. The outputs equal the K rolled crops' own (colours included), so nothing but the cost changes."""
    import greenhouse_vision.models.pointnet2 as module

    calls = {"fps": 0, "ball": 0}

    def counted(name, function):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return function(*args, **kwargs)

        return wrapper

    monkeypatch.setattr(module, "farthest_point_sample", counted("fps", module.farthest_point_sample))
    monkeypatch.setattr(module, "ball_query", counted("ball", module.ball_query))
    model = _randomise_head(PointNet2Volume(use_colors=True, test_rotations=4))
    clouds = torch.cat([_fruit(120) + torch.tensor([0.04, 0.01, 0.0]), _fruit(120, seed=2)])
    colors = torch.rand(2, 120, 3, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out = model(clouds, colors=colors)
        assert calls == {"fps": 2, "ball": 2}  # one per stage, whatever the rolls
        model.test_rotations = 1
        views = [model(_roll(clouds, 2 * math.pi * k / 4), colors=colors)["log_volume"] for k in range(4)]
    torch.testing.assert_close(out["log_volume"], torch.stack(views).mean(0), atol=1e-5, rtol=0)
    assert calls == {"fps": 2 + 4 * 2, "ball": 2 + 4 * 2}  # each rolled crop on its own: its own sampling

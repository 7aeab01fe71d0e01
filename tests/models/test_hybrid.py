import pytest
import torch

from greenhouse_vision.datasets import collate_crops
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.models import build_model, list_models
from greenhouse_vision.models.hybrid import HybridRansacVolume
from greenhouse_vision.models.soft_ransac import SoftRansacEllipsoid


@pytest.fixture(scope="module")
def noisy():
    crops = [generate_crop(named_set("noisy_segment"), 0, i) for i in range(6)]
    batch = collate_crops(crops)
    return batch, torch.tensor([c.volume for c in crops])


def test_registered_as_a_regressor():
    assert "hybrid_ransac" in list_models("regressor")
    assert isinstance(build_model("hybrid_ransac", num_points=256), HybridRansacVolume)


def test_untrained_hybrid_is_the_soft_fitter(noisy):
    # Heads start at uniform point weights, the base threshold and no correction: the volume is soft RANSAC's.
    batch, _ = noisy
    model = HybridRansacVolume(num_hypotheses=64, threshold=5e-4).eval()
    soft = SoftRansacEllipsoid(num_hypotheses=64, threshold=5e-4)
    with torch.no_grad():
        out = model(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(2))
    fit = soft(batch["points"].double(), batch["mask"], generator=torch.Generator().manual_seed(2))
    assert out["found"].all()
    torch.testing.assert_close(out["volume"].double(), fit.volume, rtol=1e-5, atol=0)
    torch.testing.assert_close(out["threshold"], torch.full((6,), 5e-4))


def test_gradients_reach_every_head(noisy):
    batch, truth = noisy
    model = HybridRansacVolume(num_hypotheses=32, threshold=5e-4, sampling="gumbel", adaptive_threshold=True)
    with torch.no_grad():  # give the zero-initialised output layers weights so that their inputs matter
        for layer in (model.point_out, model.threshold_head, model.correction_head[-1]):
            layer.weight.normal_(0, 0.01)
    out = model(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(0))
    loss = (out["log_volume"] - torch.log(truth * 1e6)).abs().mean() + out["aux_log_volume"].mean()
    loss.backward()
    parameters = dict(model.named_parameters())
    heads = ("point_out", "threshold_head", "correction_head.2", "encoder.stages.0.mlp.0")
    for name in (f"{head}.weight" for head in heads):
        grad = parameters[name].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_point_weights_act_through_the_fitter(noisy):
    # no correction head and a loss on the fit alone: the point head's gradient can only come through soft RANSAC
    batch, truth = noisy
    model = HybridRansacVolume(num_hypotheses=32, threshold=5e-4, correction=False, adaptive_threshold=False)
    out = model(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(0))
    (out["log_volume"] - torch.log(truth * 1e6)).abs().mean().backward()
    grad = model.point_out.weight.grad[0]  # the inlier-weight channel
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_too_few_points_fall_back_to_the_regression(noisy):
    batch, _ = noisy
    mask = batch["mask"].clone()
    mask[0, 6:] = False  # 6 valid points: no 9-point sample
    model = HybridRansacVolume(num_hypotheses=64, threshold=5e-4)
    out = model(batch["points"], mask, generator=torch.Generator().manual_seed(0))
    assert not out["found"][0] and out["found"][1:].all()
    torch.testing.assert_close(out["log_volume"][0], out["aux_log_volume"][0])
    out["log_volume"].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_bad_arguments():
    with pytest.raises(ValueError, match="sampling"):
        HybridRansacVolume(sampling="reinforce")
    with pytest.raises(ValueError, match="fit_dtype"):
        HybridRansacVolume(fit_dtype="float16")
    with pytest.raises(ValueError, match="threshold"):
        HybridRansacVolume(threshold=0.0)


def test_per_cloud_threshold_of_the_soft_fitter(noisy):
    batch, _ = noisy
    points = batch["points"].double()
    soft = SoftRansacEllipsoid(num_hypotheses=32, threshold=5e-4)
    same = soft(points, batch["mask"], generator=torch.Generator().manual_seed(1))
    given = soft(
        points, batch["mask"], generator=torch.Generator().manual_seed(1), threshold=torch.full((6,), 5e-4).double()
    )
    torch.testing.assert_close(given.volume, same.volume)
    for bad in (torch.zeros(6), torch.full((5,), 5e-4)):
        with pytest.raises(ValueError, match="threshold"):
            soft(points, batch["mask"], threshold=bad)
    with pytest.raises(ValueError, match="refit_iterations"):
        SoftRansacEllipsoid(refit_iterations=0)


def test_depth_threshold_and_gate(noisy):
    batch, truth = noisy
    model = HybridRansacVolume(num_hypotheses=32, threshold=5e-4, depth_threshold=0.002, gate=True)
    out = model(batch["points"], batch["mask"], generator=torch.Generator().manual_seed(0))
    depth = (batch["points"] * batch["mask"].unsqueeze(-1)).sum(1)[:, 2] / batch["mask"].sum(1)
    torch.testing.assert_close(out["threshold"], 5e-4 + 0.002 * depth.square(), rtol=1e-5, atol=0)
    # the gate starts near the fit (σ(3) ≈ 0.95) and learns from the gap between fit and regression
    fit, regression = out["fit_log_volume"], out["aux_log_volume"]
    torch.testing.assert_close(out["log_volume"], 0.9526 * fit + 0.0474 * regression, rtol=0, atol=1e-3)
    (out["log_volume"] - torch.log(truth * 1e6)).abs().mean().backward()
    assert model.gate_head[-1].bias.grad.abs() > 0
    with pytest.raises(ValueError, match="depth_threshold"):
        HybridRansacVolume(depth_threshold=-1.0)

"""`VolumeLoss`: each term's known answer, the label weights, and what the heteroscedastic term may train."""

import math

import pytest
import torch

from greenhouse_vision.models.losses import VolumeLoss


def _batch(volumes_cm3, semiaxes_cm=None, weight=None):
    batch = {"volume": torch.tensor(volumes_cm3, dtype=torch.float64) * 1e-6}
    count = len(volumes_cm3)
    axes = torch.full((count, 3), float("nan"), dtype=torch.float64) if semiaxes_cm is None else semiaxes_cm
    batch["semiaxes"] = axes * 1e-2
    if weight is not None:
        batch["weight"] = torch.tensor(weight, dtype=torch.float64)
    return batch


def test_each_term_has_its_known_value():
    true = [100.0, 200.0, float("nan")]  # the third crop has no label: weight 0
    predicted = torch.log(torch.tensor([110.0, 150.0, 5.0], dtype=torch.float64))
    errors = [math.log(110 / 100), math.log(200 / 150)]
    out = {"log_volume": predicted}
    assert VolumeLoss()(out, _batch(true)).item() == pytest.approx(sum(errors) / 2)
    weighted = VolumeLoss()(out, _batch(true, weight=[1.0, 0.25, 1.0])).item()
    assert weighted == pytest.approx((errors[0] + 0.25 * errors[1]) / 1.25)
    aux = torch.log(torch.tensor([100.0, 100.0, 1.0], dtype=torch.float64))
    with_aux = VolumeLoss(aux_weight=0.5)({**out, "aux_log_volume": aux}, _batch(true)).item()
    assert with_aux == pytest.approx(sum(errors) / 2 + 0.5 * (0 + math.log(2)) / 2)
    axes = torch.tensor([[3.0, 3.0, 2.0], [float("nan")] * 3, [1.0, 1.0, 1.0]], dtype=torch.float64)
    log_axes = torch.log(torch.tensor([[3.0, 3.0, 4.0]] * 3, dtype=torch.float64))
    with_axes = VolumeLoss(semiaxes_weight=0.1)({**out, "log_semiaxes": log_axes}, _batch(true, axes)).item()
    assert with_axes == pytest.approx(sum(errors) / 2 + 0.1 * math.log(2) / 3)  # only the first crop has axes


def test_the_scale_term_is_the_laplace_nll_and_trains_only_the_scale():
    true = [100.0, 200.0]
    predicted = torch.log(torch.tensor([110.0, 150.0], dtype=torch.float64)).requires_grad_()
    log_scale = torch.log(torch.tensor([0.05, 0.5], dtype=torch.float64)).requires_grad_()
    out = {"log_volume": predicted, "log_volume_scale": log_scale}
    loss = VolumeLoss(scale_weight=0.2)(out, _batch(true))
    errors = torch.tensor([math.log(1.1), math.log(200 / 150)], dtype=torch.float64)
    nll = errors / torch.tensor([0.05, 0.5], dtype=torch.float64) + log_scale.detach()
    assert loss.item() == pytest.approx(errors.mean().item() + 0.2 * nll.mean().item())
    loss.backward()
    # the volume's gradient is the L1 term's alone: sign(error) / 2 — the scale does not pull it
    torch.testing.assert_close(predicted.grad, torch.tensor([0.5, -0.5], dtype=torch.float64))
    # d/d log b of |e| / b + log b = 1 − |e| / b: zero where the scale equals the error
    torch.testing.assert_close(log_scale.grad, 0.2 * (1 - errors / torch.tensor([0.05, 0.5])) / 2)
    best = torch.log(errors).requires_grad_()
    VolumeLoss(scale_weight=1.0)({"log_volume": predicted.detach(), "log_volume_scale": best}, _batch(true)).backward()
    torch.testing.assert_close(best.grad, torch.zeros(2, dtype=torch.float64))
    weighted = VolumeLoss(scale_weight=0.2)(out, _batch(true, weight=[1.0, 0.25])).item()  # label weights apply
    assert weighted == pytest.approx(
        (errors[0] + 0.25 * errors[1]).item() / 1.25 + 0.2 * (nll[0] + 0.25 * nll[1]).item() / 1.25
    )
    off = VolumeLoss(scale_weight=0.0)(out, _batch(true))  # weight 0: the head's output is ignored
    assert off.item() == pytest.approx(errors.mean().item())

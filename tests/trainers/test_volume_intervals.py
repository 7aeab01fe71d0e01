"""What the volume task's interval curves read of a batch, and the split-half coverage it logs each epoch."""

import math

import pytest
import torch

from greenhouse_vision.trainers.volume import _interval_inputs, _split_coverage, _stack_interval_inputs


def _parts(count: int, sigma: float, seed: int, batch: int = 50) -> list[dict]:
    """Batches of crops whose log-volume error is N(0, σ²), as `_interval_inputs` gives them."""
    generator = torch.Generator().manual_seed(seed)
    parts = []
    for start in range(0, count, batch):
        size = min(batch, count - start)
        true = 50 + 300 * torch.rand(size, generator=generator, dtype=torch.float64)
        error = sigma * torch.randn(size, generator=generator, dtype=torch.float64)
        points = torch.zeros(size, 20, 3, dtype=torch.float64)
        points[..., 2] = 0.4 + 0.9 * torch.rand(size, 1, generator=generator, dtype=torch.float64)
        mask = torch.arange(20) < torch.randint(12, 21, (size, 1), generator=generator)
        out = {"volume": true * torch.exp(error) * 1e-6, "log_volume_scale": torch.full((size,), math.log(sigma))}
        parts.append(_interval_inputs(out, {"points": points, "mask": mask, "volume": true * 1e-6}))
    return parts


def test_interval_inputs_read_logs_depth_points_and_the_heads_scale():
    points = torch.tensor([[[0.0, 0.0, 0.5], [0.0, 0.0, 0.7], [0.0, 0.0, 0.9], [9.0, 9.0, 9.0]]])
    mask = torch.tensor([[True, True, True, False]])  # the masked row's depth is not the median's
    out = {"volume": torch.tensor([2e-4]), "log_volume_scale": torch.tensor([-1.5])}
    part = _interval_inputs(out, {"points": points, "mask": mask, "volume": torch.tensor([1e-4])})
    assert part["log_predicted"].item() == pytest.approx(math.log(200.0), rel=1e-6)
    assert part["log_true"].item() == pytest.approx(math.log(100.0), rel=1e-6)
    assert part["distance"].item() == pytest.approx(0.7) and part["points"].item() == 3
    _, _, features = _stack_interval_inputs([part])
    assert features["log_scale"][0] == pytest.approx(-1.5)
    assert features["log_distance"][0] == pytest.approx(math.log(0.7)) and features["log_points"][0] == math.log(3)


def test_split_half_coverage_is_nominal_on_known_errors():
    coverage, width = _split_coverage(_parts(1200, sigma=0.1, seed=0), "m")
    assert coverage == pytest.approx(0.9, abs=0.04)  # 600 scored crops: binomial sd 0.012
    assert width == pytest.approx(2 * math.sinh(1.645 * 0.1), rel=0.15)  # a Gaussian's 90 % interval / volume
    assert _split_coverage(_parts(50, sigma=0.1, seed=1), "m") is None  # 25 crops per half: too few to calibrate

import pytest
import torch

from greenhouse_vision.trainers.metrics import best_threshold, binary_at, volume_errors


def test_best_threshold_known_answers():
    labels = torch.tensor([0, 0, 1, 1])
    assert best_threshold(torch.tensor([0.1, 0.4, 0.6, 0.9]), labels) == (0.5, 1.0)
    threshold, accuracy = best_threshold(torch.tensor([0.1, 0.6, 0.7, 0.9]), labels)
    assert threshold == pytest.approx(0.65) and accuracy == 1.0
    # Everything positive is best when every label is positive.
    threshold, accuracy = best_threshold(torch.tensor([0.2, 0.3], dtype=torch.float64), torch.tensor([1, 1]))
    assert accuracy == 1.0 and threshold <= 0.2


def test_binary_at_and_volume_errors():
    p, y = torch.tensor([0.2, 0.7, 0.8, 0.4]), torch.tensor([0, 1, 0, 1])
    assert binary_at(p, y, 0.5) == {"accuracy": 0.5, "precision": 0.5, "recall": 0.5}
    errors = volume_errors(torch.tensor([1.1, 0.9, 2.0]), torch.tensor([1.0, 1.0, 2.0]))
    assert errors["mrve"] == pytest.approx(0.2 / 3) and errors["total_rve"] == pytest.approx(0.0)
    assert errors["mae_cm3"] == pytest.approx(0.2 / 3 * 1e6)

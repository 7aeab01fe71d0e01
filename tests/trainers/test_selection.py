"""The refit's epoch count: the latest epoch within noise of the best, never the first to touch a saturated curve."""

import math

import pytest

from greenhouse_vision.trainers.selection import choose_epoch


def test_the_latest_epoch_within_one_photo_or_two_standard_errors_of_the_best():
    # 22 validation photos: the curve touches 1.0 at epoch 2; two standard errors at p = 23/24 are 0.085 (1.9
    # photos), so a later 0.955 (one photo off) is noise and 0.909 (two) is not
    curve = [0.5, 0.9, 1.0, 0.95, 1.0, 0.955, 0.909]
    assert choose_epoch(curve, "max", 22) == 5
    assert choose_epoch(curve, "max", 22 * 25) == 4  # the same curve on 550 photos: 0.955 is a real drop
    # 400 photos: one standard error at b = 0.95 is ≈ 0.011 (p = 381/402), so 0.92 is a real drop and 0.935 is not
    p = (0.95 * 400 + 1) / 402
    assert math.sqrt(p * (1 - p) / 400) == pytest.approx(0.0111, abs=1e-4)
    assert choose_epoch([0.7, 0.95, 0.935, 0.92], "max", 400) == 2
    # at 10 000 photos two standard errors are 0.0044: a later 0.9499 is within them
    assert choose_epoch([0.95, 0.9, 0.9499], "max", 10_000) == 2
    # a loss (mode min): only ties count, the later one wins; NaN epochs are skipped
    assert choose_epoch([0.9, 0.3, 0.5, 0.3, float("nan")], "min", 10) == 3
    assert choose_epoch([0.2, float("nan")], "max", 0) == 0
    with pytest.raises(ValueError, match="no validation scores"):
        choose_epoch([], "max", 10)
    with pytest.raises(ValueError, match="every validation score is NaN"):
        choose_epoch([float("nan")], "max", 10)

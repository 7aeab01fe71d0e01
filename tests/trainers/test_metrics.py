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


def test_volume_errors_on_skewed_unequal_hand_computed_volumes():
    # true 1, 2, 4 m³; predicted 1.5 (+50 %), 1.8 (−10 %), 4.4 (+10 %); one crop without a truth (NaN), one zero
    predicted = torch.tensor([1.5, 1.8, 4.4, 9.0, 9.0])
    true = torch.tensor([1.0, 2.0, 4.0, float("nan"), 0.0])
    errors = volume_errors(predicted, true)
    assert errors["mrve"] == pytest.approx((0.5 + 0.1 + 0.1) / 3)
    assert errors["median_rve"] == pytest.approx(0.1)  # the mean is 0.233
    assert errors["total_rve"] == pytest.approx(abs(7.7 - 7.0) / 7.0)  # signed sums, not a sum of |errors|
    assert errors["mae_cm3"] == pytest.approx((0.5 + 0.2 + 0.4) / 3 * 1e6)
    assert errors["bias"] == pytest.approx((1.5 + 0.9 + 1.1) / 3 - 1)  # mean predicted/true − 1
    under = volume_errors(torch.tensor([0.5, 1.0]), torch.tensor([1.0, 2.0]))
    assert under["bias"] == pytest.approx(-0.5) and under["total_rve"] == pytest.approx(0.5)


def test_best_threshold_prefers_the_tie_nearest_one_half_and_scores_accuracy():
    # every threshold in (0.3, 0.8] separates these perfectly; the tie nearest 0.5 is 0.5 itself
    labels = torch.tensor([0, 0, 1, 1])
    assert best_threshold(torch.tensor([0.2, 0.3, 0.8, 0.9]), labels) == (0.5, 1.0)
    # no threshold is perfect: 0.5 gets 2 of 4, the midpoints 0.25 and 0.75 get 3 of 4 (equally near 0.5: the
    # lower, first among the candidates, wins)
    threshold, accuracy = best_threshold(torch.tensor([0.1, 0.6, 0.4, 0.9]), labels)
    assert accuracy == pytest.approx(0.75) and threshold == pytest.approx(0.25)
    threshold, accuracy = best_threshold(torch.tensor([0.1, 0.6, 0.4, 0.9, 0.45]), torch.tensor([0, 0, 1, 1, 1]))
    assert accuracy == pytest.approx(0.8) and threshold == pytest.approx(0.25)  # 0.75 now scores 3 of 5
    # all negatives: a threshold above every probability (the top midpoint is 0.35, accuracy 1)
    threshold, accuracy = best_threshold(torch.tensor([0.2, 0.3, 0.4]), torch.tensor([0, 0, 0]))
    assert accuracy == 1.0 and threshold > 0.4
    # the threshold is inclusive: p == threshold calls positive
    threshold, accuracy = best_threshold(torch.tensor([0.2, 0.5, 0.7]), torch.tensor([0, 1, 1]))
    assert binary_at(torch.tensor([0.2, 0.5, 0.7]), torch.tensor([0, 1, 1]), threshold)["accuracy"] == 1.0
    assert (threshold, accuracy) == (0.5, 1.0)  # 0.5 itself scores 3 of 3 only if p = 0.5 counts as positive


def test_binary_at_on_uneven_counts_and_empty_calls():
    p = torch.tensor([0.9, 0.8, 0.6, 0.3, 0.2, 0.5])
    y = torch.tensor([1, 0, 1, 1, 0, 0])
    # ≥ 0.5 calls 0.9, 0.8, 0.6, 0.5: tp = 2 of 4 called, of 3 positives; correct = 2 tp + 1 tn (0.2)
    assert binary_at(p, y, 0.5) == {"accuracy": pytest.approx(3 / 6), "precision": 0.5, "recall": pytest.approx(2 / 3)}
    assert binary_at(p, y, 0.95) == {"accuracy": 0.5, "precision": 0.0, "recall": 0.0}  # nothing called: no 0/0
    assert binary_at(p, y, 0.6)["precision"] == pytest.approx(2 / 3)  # 0.6 itself is called


def test_collectors_gather_every_update_in_order():
    from greenhouse_vision.trainers.metrics import Collector, VolumeMetrics

    collector = Collector()
    collector.update(torch.tensor([[1.0, 2.0]]), torch.tensor([[1.5, 2.5]]))
    collector.update(torch.tensor([3.0]), torch.tensor([3.5]))
    predicted, true = collector.compute()
    assert predicted.tolist() == [1.0, 2.0, 3.0] and true.tolist() == [1.5, 2.5, 3.5]
    assert predicted.dtype == torch.float64
    metrics = VolumeMetrics()
    metrics.update(torch.tensor([1.1, 0.9]), torch.tensor([1.0, 1.0]))
    metrics.update(torch.tensor([2.0]), torch.tensor([2.0]))
    assert metrics.compute()["mrve"] == pytest.approx(0.2 / 3)
    metrics.reset()
    metrics.update(torch.tensor([4.0]), torch.tensor([2.0]))
    assert metrics.compute()["mrve"] == pytest.approx(1.0)  # reset forgets the first epoch


def test_figures_show_what_they_say():
    from greenhouse_vision.trainers.metrics import confusion_figure, image_grid_figure, volume_figure

    figure = volume_figure(torch.tensor([1.1e-4, 0.9e-4]), torch.tensor([1e-4, 1e-4]), title="val")
    scatter, histogram = figure.axes
    assert scatter.get_title() == "val" and histogram.get_title() == "MRVE 0.100"
    assert scatter.get_xlabel() == "true volume (cm³)" and scatter.get_ylabel() == "predicted volume (cm³)"
    (line,) = scatter.get_lines()  # the diagonal from the smallest to the largest volume, in cm³
    assert list(line.get_xdata()) == pytest.approx([90.0, 110.0]) and list(line.get_ydata()) == pytest.approx(
        [90.0, 110.0]
    )
    offsets = scatter.collections[0].get_offsets()
    assert offsets[:, 0].tolist() == pytest.approx([100.0, 100.0]) and offsets[:, 1].tolist() == pytest.approx(
        [110.0, 90.0]
    )
    confusion = confusion_figure(torch.tensor([[5, 1], [2, 7]]), ("healthy", "mildew"))
    texts = {(round(t.get_position()[0]), round(t.get_position()[1])): t.get_text() for t in confusion.axes[0].texts}
    assert texts == {(0, 0): "5", (1, 0): "1", (0, 1): "2", (1, 1): "7"}  # (column, row): row = true class
    assert [t.get_text() for t in confusion.axes[0].get_xticklabels()] == ["healthy", "mildew"]
    assert confusion.axes[0].get_xlabel() == "predicted" and confusion.axes[0].get_ylabel() == "true"
    grid = image_grid_figure(torch.rand(5, 3, 8, 8), [f"img {i}" for i in range(5)], columns=2)
    assert len(grid.axes) == 6 and [a.get_title() for a in grid.axes[:5]] == [f"img {i}" for i in range(5)]
    assert grid.axes[0].get_images()[0].get_array().shape == (8, 8, 3) and not grid.axes[5].get_images()
    assert not any(axis.axison for axis in grid.axes)  # pictures without ticks, the spare cell blank


def test_best_threshold_breaks_ties_towards_one_half_not_away_from_it():
    # 0.45 and 0.5 both separate perfectly; 0.5 is nearer one half (a tie-break towards −0.5 would give 0.45)
    assert best_threshold(torch.tensor([0.1, 0.2, 0.7, 0.9]), torch.tensor([0, 0, 1, 1])) == (0.5, 1.0)


def test_the_error_histogram_keeps_the_sign_and_clips_at_one():
    from greenhouse_vision.trainers.metrics import volume_figure

    figure = volume_figure(torch.tensor([0.8, 1.1, 5.0]), torch.tensor([1.0, 1.0, 1.0]))
    patches = figure.axes[1].patches
    left = min(p.get_x() for p in patches)
    right = max(p.get_x() + p.get_width() for p in patches)
    assert left == pytest.approx(-0.2) and right == pytest.approx(1.0)  # −20 %, +10 %, +400 % clipped to +100 %
    assert sum(p.get_height() for p in patches) == 3


def test_metric_edges_the_mutants_asked_for():
    from greenhouse_vision.trainers.metrics import image_grid_figure, volume_figure

    f64 = lambda *values: torch.tensor(values, dtype=torch.float64)
    errors = volume_errors(f64(3.0e-6), f64(1.0e-6))  # 3 cm³ for 1: the sum triples
    assert errors["total_rve"] == pytest.approx(2.0, rel=1e-12)  # not 3 mod 1
    assert errors["mae_cm3"] == pytest.approx(2.0, rel=1e-12)  # m³ → cm³ is exactly 1e6
    one = binary_at(torch.tensor([0.9, 0.1, 0.2]), torch.tensor([1, 0, 0]), 0.5)  # one called, one positive
    assert one["precision"] == 1.0 and one["recall"] == 1.0
    threshold, accuracy = best_threshold(torch.tensor([0.2, 0.3], dtype=torch.float64), torch.tensor([1, 1]))
    assert accuracy == 1.0 and threshold == pytest.approx(0.2 - 1e-9, abs=1e-12)  # just below the lowest
    figure = volume_figure(f64(2e-6, 3e-6), f64(2e-6, 2e-6))
    offsets = figure.axes[0].collections[0].get_offsets()
    assert offsets[:, 1].tolist() == pytest.approx([2.0, 3.0], rel=1e-12)  # exactly cm³
    assert offsets[:, 0].tolist() == pytest.approx([2.0, 2.0], rel=1e-12)
    assert len(image_grid_figure(torch.rand(4, 3, 4, 4), list("abcd"), columns=2).axes) == 4  # 2 × 2, not 3 × 2
    assert len(image_grid_figure(torch.rand(0, 3, 4, 4), [], columns=3).axes) == 3  # an empty grid keeps one row

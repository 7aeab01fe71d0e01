"""Volume metrics (synchronised across DDP ranks) and the figures logged to TensorBoard."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchmetrics import Metric  # noqa: E402

__all__ = [
    "Collector",
    "best_threshold",
    "binary_at",
    "VolumeMetrics",
    "volume_errors",
    "volume_figure",
    "confusion_figure",
    "image_grid_figure",
]


def volume_errors(predicted, true) -> dict[str, float]:
    """MRVE, median RVE, total RVE (|Σv̂ − Σv| / Σv) and mean absolute error in cm³, from m³ tensors.

    Crops without a true volume (NaN: e.g. a teacher found no fit for them) are left out.
    """
    predicted, true = predicted.double(), true.double()
    known = torch.isfinite(true) & (true > 0)
    predicted, true = predicted[known], true[known]
    rve = (predicted - true).abs() / true
    return {
        "mrve": float(rve.mean()),
        "median_rve": float(rve.median()),
        "total_rve": float((predicted.sum() - true.sum()).abs() / true.sum()),
        "mae_cm3": float((predicted - true).abs().mean() * 1e6),
        "bias": float((predicted / true).mean() - 1),
    }


class Collector(Metric):
    """Collects ``(predicted, true)`` values over an epoch, gathered across DDP ranks."""

    full_state_update = False

    def __init__(self):
        super().__init__()
        self.add_state("predicted", default=[], dist_reduce_fx="cat")
        self.add_state("true", default=[], dist_reduce_fx="cat")

    def update(self, predicted: torch.Tensor, true: torch.Tensor) -> None:
        self.predicted.append(predicted.detach().double().flatten())
        self.true.append(true.detach().double().flatten())

    def values(self) -> tuple[torch.Tensor, torch.Tensor]:
        cat = lambda state: torch.cat(state) if isinstance(state, list) else state
        return cat(self.predicted), cat(self.true)

    def compute(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.values()


class VolumeMetrics(Collector):
    """Predicted and true volumes (m³); `compute` returns `volume_errors`."""

    def compute(self) -> dict[str, float]:
        predicted, true = self.values()
        return volume_errors(predicted, true)


def best_threshold(probability: torch.Tensor, label: torch.Tensor) -> tuple[float, float]:
    """The decision threshold on P(positive) with the highest accuracy (ties: nearest 0.5), and that accuracy."""
    p, y = probability.double().flatten(), label.flatten().bool()
    values = torch.unique(p)
    candidates = torch.cat([torch.tensor([0.5], dtype=p.dtype), (values[1:] + values[:-1]) / 2, values[:1] - 1e-9])
    accuracy = ((p.unsqueeze(0) >= candidates.unsqueeze(1)) == y.unsqueeze(0)).double().mean(1)
    best = accuracy.max()
    tied = candidates[accuracy == best]
    choice = tied[(tied - 0.5).abs().argmin()]
    return float(choice), float(best)


def binary_at(probability: torch.Tensor, label: torch.Tensor, threshold: float) -> dict[str, float]:
    """Accuracy, precision and recall when P(positive) ≥ ``threshold`` calls positive."""
    called, y = probability.flatten() >= threshold, label.flatten().bool()
    tp = float((called & y).sum())
    return {
        "accuracy": float((called == y).double().mean()),
        "precision": tp / max(1.0, float(called.sum())),
        "recall": tp / max(1.0, float(y.sum())),
    }


def volume_figure(predicted, true, title: str = ""):
    """Predicted vs true volume (cm³) and a histogram of signed relative errors, side by side."""
    predicted = predicted.double().cpu() * 1e6
    true = true.double().cpu() * 1e6
    figure, (scatter, histogram) = plt.subplots(1, 2, figsize=(9, 4))
    scatter.scatter(true, predicted, s=6, alpha=0.5)
    low, high = float(min(true.min(), predicted.min())), float(max(true.max(), predicted.max()))
    scatter.plot([low, high], [low, high], "k--", linewidth=1)
    scatter.set_xlabel("true volume (cm³)")
    scatter.set_ylabel("predicted volume (cm³)")
    scatter.set_title(title or "predicted vs true")
    error = (predicted - true) / true
    histogram.hist(error.clamp(-1, 1).numpy(), bins=50)
    histogram.set_xlabel("relative volume error (clipped to ±1)")
    histogram.set_ylabel("crops")
    histogram.set_title(f"MRVE {float(error.abs().mean()):.3f}")
    figure.tight_layout()
    return figure


def confusion_figure(confusion, class_names=("negative", "positive")):
    """A 2×2 confusion matrix (rows true, columns predicted) with counts."""
    matrix = confusion.cpu().numpy()
    figure, axis = plt.subplots(figsize=(3.6, 3.2))
    axis.imshow(matrix, cmap="Blues")
    for (i, j), value in np.ndenumerate(matrix):
        axis.text(j, i, str(int(value)), ha="center", va="center", color="black")
    axis.set_xticks(range(len(class_names)), class_names, rotation=20)
    axis.set_yticks(range(len(class_names)), class_names)
    axis.set_xlabel("predicted")
    axis.set_ylabel("true")
    figure.tight_layout()
    return figure


def image_grid_figure(images, titles, columns: int = 4):
    """Images ``(3, H, W)`` in [0, 1] in a grid with a title each (e.g. misclassified examples)."""
    rows = max(1, -(-len(images) // columns))
    figure, axes = plt.subplots(rows, columns, figsize=(2.4 * columns, 2.6 * rows), squeeze=False)
    for axis in axes.flat:
        axis.axis("off")
    for axis, image, title in zip(axes.flat, images, titles):
        axis.imshow(image.permute(1, 2, 0).numpy())
        axis.set_title(title, fontsize=8)
    figure.tight_layout()
    return figure

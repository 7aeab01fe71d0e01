"""Annotator agreement on shared images: pairwise fraction matching, Cohen's κ, the consensus subset.

    python -m greenhouse_vision.datasets.annotators labels.csv [--out runs/agreement] [--min-annotators 2]

``labels.csv`` has ``image,annotator,label``. Agreement between two annotators is measured on the images both
labelled; the mean off-diagonal agreement is the ceiling a model can be expected to reach against any single
annotator. The consensus subset holds the images on which every annotator who saw them agrees (and at least
``min_annotators`` did).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np

__all__ = [
    "Agreement",
    "agreement",
    "cohen_kappa",
    "heatmap",
    "heatmap_figure",
    "main",
    "normalise_label",
    "read_annotations",
]


@dataclass
class Agreement:
    annotators: list[str]
    fraction: np.ndarray  # (A, A) fraction of shared images with the same label; NaN where none shared
    kappa: np.ndarray  # (A, A) Cohen's κ; NaN where undefined
    shared: np.ndarray  # (A, A) number of shared images
    mean_agreement: float  # mean of the off-diagonal fractions
    mean_kappa: float
    consensus: list[tuple[str, str]]  # (image, label)

    def to_dict(self) -> dict:
        clean = lambda m: [[None if np.isnan(v) else float(v) for v in row] for row in m]
        return {
            "annotators": self.annotators,
            "fraction": clean(self.fraction),
            "kappa": clean(self.kappa),
            "shared": self.shared.astype(int).tolist(),
            "mean_agreement": self.mean_agreement,
            "mean_kappa": self.mean_kappa,
            "consensus_size": len(self.consensus),
        }


def normalise_label(label: str) -> str:
    """Labels that differ only in case or surrounding white space are one label (``" Mildew"`` = ``"mildew"``)."""
    return " ".join(str(label).split()).casefold()


def read_annotations(path: str | Path) -> dict[str, dict[str, str]]:
    """``{annotator: {image: label}}`` from a CSV ``image,annotator,label``; labels normalised by
    `normalise_label`. A row repeating an (image, annotator) pair with the same label is ignored with a warning;
    with a different label it is an error naming both rows (which one is right cannot be guessed)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"annotation file {path} does not exist")
    labels: dict[str, dict[str, str]] = defaultdict(dict)
    seen: dict[tuple[str, str], int] = {}
    repeated = 0
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = {"image", "annotator", "label"} - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: missing columns {sorted(missing)}; expected 'image,annotator,label'")
        for line, row in enumerate(reader, start=2):
            annotator, image = row["annotator"].strip(), row["image"].strip()
            label = normalise_label(row["label"])
            if (image, annotator) in seen:
                if labels[annotator][image] != label:
                    raise ValueError(
                        f"{path}: annotator {annotator!r} labelled {image!r} twice, differently: "
                        f"{labels[annotator][image]!r} (row {seen[image, annotator]}) and {label!r} (row {line})"
                    )
                repeated += 1
                continue
            seen[image, annotator] = line
            labels[annotator][image] = label
    if repeated:
        warnings.warn(f"{path}: {repeated} repeated rows (same image, annotator and label) ignored", stacklevel=2)
    if len(labels) < 2:
        raise ValueError(f"{path}: agreement needs at least two annotators, found {len(labels)}")
    return dict(labels)


def cohen_kappa(a: list[str], b: list[str]) -> float:
    """Cohen's κ of two label lists on the same items; NaN when chance agreement is 1 (a single label)."""
    if not a:
        return float("nan")
    categories = sorted(set(a) | set(b))
    observed = float(np.mean([x == y for x, y in zip(a, b)]))
    expected = sum((a.count(c) / len(a)) * (b.count(c) / len(b)) for c in categories)
    return float("nan") if expected >= 1 else (observed - expected) / (1 - expected)


def agreement(labels: dict[str, dict[str, str]], min_annotators: int = 2) -> Agreement:
    """Pairwise agreement and κ, their off-diagonal means, and the consensus subset."""
    names = sorted(labels)
    size = len(names)
    fraction = np.full((size, size), np.nan)
    kappa = np.full((size, size), np.nan)
    shared = np.zeros((size, size))
    for i in range(size):
        fraction[i, i], kappa[i, i], shared[i, i] = 1.0, 1.0, len(labels[names[i]])
    for i, j in combinations(range(size), 2):
        common = sorted(set(labels[names[i]]) & set(labels[names[j]]))
        a = [labels[names[i]][k] for k in common]
        b = [labels[names[j]][k] for k in common]
        shared[i, j] = shared[j, i] = len(common)
        if common:
            fraction[i, j] = fraction[j, i] = float(np.mean([x == y for x, y in zip(a, b)]))
            kappa[i, j] = kappa[j, i] = cohen_kappa(a, b)
    off = ~np.eye(size, dtype=bool)
    by_image: dict[str, list[str]] = defaultdict(list)
    for annotator in names:
        for image, label in labels[annotator].items():
            by_image[image].append(label)
    consensus = [
        (image, votes[0])
        for image, votes in sorted(by_image.items())
        if len(votes) >= min_annotators and len(set(votes)) == 1
    ]
    return Agreement(
        annotators=names,
        fraction=fraction,
        kappa=kappa,
        shared=shared,
        mean_agreement=float(np.nanmean(fraction[off])) if np.isfinite(fraction[off]).any() else float("nan"),
        mean_kappa=float(np.nanmean(kappa[off])) if np.isfinite(kappa[off]).any() else float("nan"),
        consensus=consensus,
    )


def heatmap_figure(result: Agreement):
    """The agreement and κ matrices side by side, each cell labelled ("–" where undefined), colours on [0, 1]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    size = len(result.annotators)
    figure, axes = plt.subplots(1, 2, figsize=(4 + 2 * size, 2 + size))
    for axis, matrix, title in ((axes[0], result.fraction, "agreement"), (axes[1], result.kappa, "Cohen's κ")):
        axis.imshow(matrix, vmin=0, vmax=1, cmap="viridis")
        for (i, j), value in np.ndenumerate(matrix):
            axis.text(j, i, "–" if np.isnan(value) else f"{value:.2f}", ha="center", va="center", color="white")
        axis.set_xticks(range(size), result.annotators, rotation=30)
        axis.set_yticks(range(size), result.annotators)
        axis.set_title(f"{title} (mean off-diagonal {np.nanmean(matrix[~np.eye(size, dtype=bool)]):.2f})")
    figure.tight_layout()
    return figure


def heatmap(result: Agreement, path: str | Path) -> Path:
    """`heatmap_figure` saved as a PNG (120 dpi) at ``path`` (its folder made when missing)."""
    import matplotlib.pyplot as plt

    figure = heatmap_figure(result)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("labels", help="CSV with image,annotator,label")
    parser.add_argument("--out", default="runs/agreement", help="folder for agreement.json, heatmap and consensus")
    parser.add_argument("--min-annotators", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        result = agreement(read_annotations(args.labels), args.min_annotators)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width = max(len(n) for n in result.annotators)
    print(" " * width + "  " + "  ".join(f"{n:>{width}}" for n in result.annotators))
    for name, row in zip(result.annotators, result.fraction):
        print(f"{name:>{width}}  " + "  ".join(f"{v:>{width}.2f}" for v in row))
    print(
        f"mean off-diagonal agreement {result.mean_agreement:.3f}, mean Cohen's κ {result.mean_kappa:.3f}, "
        f"consensus subset {len(result.consensus)} images"
    )
    (out / "agreement.json").write_text(json.dumps(result.to_dict(), indent=2))
    with (out / "consensus.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "label"])
        writer.writerows(result.consensus)
    print(f"heatmap: {heatmap(result, out / 'agreement.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

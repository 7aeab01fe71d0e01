"""Leaf images for mildew classification: indexing, group-aware stratified split, class balancing, loading.

Sources are an image folder (``root/<class folder>/*.jpg``) or a ``labels.csv`` with ``path,label[,group]``
(paths relative to the CSV). A config maps folder names / labels onto the two classes, ``negative`` (healthy)
and ``positive`` (powdery mildew). The split is made per class and per ``group`` (a leaf, plant or video
sequence) **before** any balancing, so no copy of a training image reaches validation or test.
"""

from __future__ import annotations

import csv
import logging
import random
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from greenhouse_vision.preprocess import RESIZE_MODES, read_image, resize_image, resize_mode

__all__ = [
    "IMAGE_SUFFIXES",
    "VARIANTS",
    "LeafRecord",
    "Sample",
    "index_images",
    "split_records",
    "balance",
    "class_counts",
    "read_image",
    "resize_image",
    "RESIZE_MODES",
    "check_image_size",
    "LeafImages",
]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
VARIANTS = ("undersample", "duplicate", "augment")
NEGATIVE, POSITIVE = 0, 1


@dataclass(frozen=True)
class LeafRecord:
    """One image: ``label`` 0 (negative, healthy) or 1 (positive, mildew); ``group`` keeps near-duplicates together."""

    path: str
    label: int
    group: str


@dataclass(frozen=True)
class Sample:
    """A record in a (balanced) training list; ``strong`` selects the strong augmentation for this copy."""

    record: LeafRecord
    strong: bool = False


def _class_lookup(classes: Mapping[str, Sequence[str]]) -> dict[str, int]:
    if set(classes) != {"negative", "positive"}:
        raise ValueError(f"classes must map 'negative' and 'positive' to folder names / labels, got {sorted(classes)}")
    lookup = {}
    for index, key in enumerate(("negative", "positive")):
        names = [classes[key]] if isinstance(classes[key], str) else list(classes[key])
        for name in names:
            lookup[str(name)] = index
    return lookup


def _readable(path: Path) -> bool:
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.verify()
        return True
    except Exception:  # noqa: BLE001 - any decoder complaint means the file cannot be used
        return False


def check_image_source(source: str | Path) -> None:
    """A labelled image source is a folder or a labels .csv; anything else (a photo) raises a clear ValueError."""
    source = Path(source)
    if source.is_file() and source.suffix.lower() != ".csv":
        raise ValueError(
            f"{source} is a {source.suffix or 'suffix-less'} file, not a labels .csv: give a folder with one "
            "sub-folder per class, or a labels.csv (path,label[,group]); for unlabelled photos use gv-predict"
        )


def index_images(source: str | Path, classes: Mapping[str, Sequence[str]], verify: bool = True) -> list[LeafRecord]:
    """Index an image folder or a ``labels.csv``.

    Args:
        source: a folder with one sub-folder per class name, or a CSV ``path,label[,group]``.
        classes: ``{"negative": [names...], "positive": [names...]}``.
        verify: check every file's header; unreadable images are skipped with one counted warning.

    Raises:
        ValueError: unknown class folders/labels, an empty class folder, only one class, missing CSV columns.
        FileNotFoundError: the source does not exist.
    """
    source = Path(source)
    lookup = _class_lookup(classes)
    if not source.exists():
        raise FileNotFoundError(f"image source {source} does not exist")
    rows: list[tuple[Path, str, str]] = []
    if source.is_file():
        check_image_source(source)
        with source.open(newline="") as handle:
            reader = csv.DictReader(handle)
            missing = {"path", "label"} - set(reader.fieldnames or [])
            if missing:
                raise ValueError(f"{source}: missing columns {sorted(missing)}; expected 'path,label[,group]'")
            for row in reader:
                path = source.parent / row["path"]
                rows.append((path, row["label"], row.get("group") or row["path"]))
    else:
        folders = sorted(p for p in source.iterdir() if p.is_dir())
        unknown = [f.name for f in folders if f.name not in lookup]
        if unknown:
            raise ValueError(f"{source}: unknown class folders {unknown}; configured names: {sorted(lookup)}")
        for folder in folders:
            files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise ValueError(f"{folder}: class folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
            rows += [(p, folder.name, str(p.relative_to(source))) for p in files]
    unknown_labels = sorted({label for _, label, _ in rows} - set(lookup))
    if unknown_labels:
        raise ValueError(f"{source}: unknown labels {unknown_labels}; configured names: {sorted(lookup)}")
    records, broken = [], []
    for path, label, group in rows:
        if not path.is_file() or (verify and not _readable(path)):
            broken.append(str(path))
            continue
        records.append(LeafRecord(str(path), lookup[label], group))
    if broken:
        log.warning("skipped %d unreadable images of %d (e.g. %s)", len(broken), len(rows), broken[0])
    present = {r.label for r in records}
    if present != {NEGATIVE, POSITIVE}:
        have = "none" if not present else ("negative" if NEGATIVE in present else "positive")
        raise ValueError(f"{source}: need images of both classes, found only {have}")
    return records


def split_records(
    records: Sequence[LeafRecord], fractions: Sequence[float] = (0.75, 0.15, 0.10), seed: int = 0
) -> list[list[LeafRecord]]:
    """Deterministic stratified split into ``len(fractions)`` parts with every group on one side.

    Per class, groups are shuffled with ``seed`` and each goes to the part furthest below its target share of
    that class's images (a group's class is its majority label).
    """
    if not fractions or any(f < 0 for f in fractions) or sum(fractions) <= 0:
        raise ValueError(f"fractions must be non-negative with a positive sum, got {list(fractions)}")
    shares = [f / sum(fractions) for f in fractions]
    groups: dict[str, list[LeafRecord]] = {}
    for record in records:
        groups.setdefault(record.group, []).append(record)
    parts: list[list[LeafRecord]] = [[] for _ in shares]
    rng = random.Random(seed)
    for label in (NEGATIVE, POSITIVE):
        mine = sorted(g for g, rs in groups.items() if Counter(r.label for r in rs).most_common(1)[0][0] == label)
        rng.shuffle(mine)
        total = sum(len(groups[g]) for g in mine)
        filled = [0] * len(shares)
        for group in mine:
            deficit = [share * total - have for share, have in zip(shares, filled)]
            target = max(range(len(shares)), key=lambda i: (deficit[i], -i))
            parts[target] += groups[group]
            filled[target] += len(groups[group])
    return parts


def balance(
    records: Sequence[LeafRecord],
    variant: str,
    seed: int = 0,
    strong_copies: int = 6,
    strong_negative_fraction: float = 6 / 7,
) -> list[Sample]:
    """The training list of a balancing ``variant``.

    - ``undersample``: every positive, and as many randomly chosen negatives;
    - ``duplicate``: every negative, and positives repeated until they match the negatives;
    - ``augment``: every image once; each positive appears ``strong_copies`` extra times with the strong
      augmentation, and a random ``strong_negative_fraction`` of the negatives get it too.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid variants: {list(VARIANTS)}")
    rng = random.Random(seed)
    negatives = [r for r in records if r.label == NEGATIVE]
    positives = [r for r in records if r.label == POSITIVE]
    if not negatives or not positives:
        raise ValueError("the training split needs images of both classes")
    if variant == "undersample":
        keep = rng.sample(negatives, min(len(negatives), len(positives)))
        return [Sample(r) for r in positives + keep]
    if variant == "duplicate":
        if len(positives) >= len(negatives):
            return [Sample(r) for r in positives + negatives]
        repeats, rest = divmod(len(negatives), len(positives))
        grown = positives * repeats + rng.sample(positives, rest)
        return [Sample(r) for r in grown + negatives]
    strong = set(rng.sample(range(len(negatives)), round(strong_negative_fraction * len(negatives))))
    samples = [Sample(r, strong=i in strong) for i, r in enumerate(negatives)]
    for record in positives:
        samples.append(Sample(record))
        samples += [Sample(record, strong=True)] * strong_copies
    return samples


def class_counts(parts: Mapping[str, Sequence[LeafRecord | Sample]]) -> dict[str, dict[str, int]]:
    """``{part: {"negative": n, "positive": p, "strong": s}}``."""
    report = {}
    for name, items in parts.items():
        labels = [item.record.label if isinstance(item, Sample) else item.label for item in items]
        strong = sum(1 for item in items if isinstance(item, Sample) and item.strong)
        report[name] = {"negative": labels.count(NEGATIVE), "positive": labels.count(POSITIVE), "strong": strong}
    return report


def check_image_size(image_size: int) -> int:
    """Image sizes must be positive multiples of 32 (the networks' total stride)."""
    if image_size <= 0 or image_size % 32:
        raise ValueError(f"image_size must be a positive multiple of 32, got {image_size}")
    return image_size


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class LeafImages(torch.utils.data.Dataset):
    """Samples → ``(image (3, S, S) float, label)``, brought to the square by `resize_image` (``resize``: the
    whole image letterboxed by default), augmented, normalised.

    ``standard`` is applied to every training copy and ``strong`` after it where a sample says so; both are
    callables on uint8 RGB arrays (albumentations ``Compose``). A file that fails to decode mid-epoch is
    replaced by the next readable sample with a warning instead of stopping training.

    Albumentations draws from generators of its own, which neither ``seed_everything`` nor a data-loader
    worker's seeding reaches: the suites are seeded here, from ``seed`` in the main process and from the
    worker's own seed (the loader's base seed, drawn from the seeded torch generator, plus its id) in a worker,
    so one seed fixes every augmentation and two workers never repeat each other's draws.
    """

    def __init__(
        self,
        samples: Sequence[Sample | LeafRecord],
        image_size: int,
        standard: Callable | None = None,
        strong: Callable | None = None,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        resize: str = "letterbox",
        seed: int = 0,
    ):
        self.samples = [s if isinstance(s, Sample) else Sample(s) for s in samples]
        self.image_size = check_image_size(image_size)
        self.resize = resize_mode(resize)
        self.seed = seed
        self._seeded_for: tuple | None = None
        self.standard, self.strong = standard, strong
        self.mean = torch.tensor(mean).view(3, 1, 1)
        self.std = torch.tensor(std).view(3, 1, 1)

    def __len__(self) -> int:
        return len(self.samples)

    def load(self, index: int) -> np.ndarray:
        """The resized ``(S, S, 3)`` uint8 image of sample ``index`` before augmentation."""
        return resize_image(read_image(self.samples[index].record.path), self.image_size, self.resize)

    def _seed_augmentations(self) -> None:
        """Seed the suites once per process: ``seed`` in the main one, the worker's seed in a worker."""
        info = torch.utils.data.get_worker_info()
        key = ("main",) if info is None else (info.id, info.seed)
        if key == self._seeded_for:
            return
        seed = self.seed if info is None else info.seed
        for offset, suite in enumerate((self.standard, self.strong)):
            if hasattr(suite, "set_random_seed"):
                suite.set_random_seed((seed + offset) % 2**32)
        self._seeded_for = key

    def __getitem__(self, index: int) -> tuple[torch.Tensor, int]:
        self._seed_augmentations()
        for attempt in range(len(self.samples)):
            current = (index + attempt) % len(self.samples)
            try:
                image = self.load(current)
                break
            except ValueError as error:
                log.warning("%s; using the next sample", error)
        else:
            raise RuntimeError("no readable image in the dataset")
        sample = self.samples[current]
        if self.standard is not None:
            image = self.standard(image=image)["image"]
        if sample.strong and self.strong is not None:
            image = self.strong(image=image)["image"]
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255)
        return (tensor - self.mean) / self.std, sample.record.label

    def labels(self) -> list[int]:
        return [s.record.label for s in self.samples]

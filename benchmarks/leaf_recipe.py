"""The package's leaf recipe beside a plain timm loop, trained and tested on the same split of real photos.

A regression of the recipe (its resizing, split, schedule or augmentation) shows here as a gap to the plain loop:
the same network (timm ``mobilenetv3_small_100`` from scratch), the same training photos, the same held-out ones.

    .venv/bin/python benchmarks/leaf_recipe.py                      # ../shared/data/cherry-leaves-sample
    .venv/bin/python benchmarks/leaf_recipe.py --shape 320x240      # the same photos as 4:3 frames
    .venv/bin/python benchmarks/leaf_recipe.py --source my_leaves/ --train-per-class 150 --set data.resize=stretch

The split: per class, groups (leaves) are shuffled with ``--seed`` and taken until ``--train-per-class`` photos
train; the rest are held out (the rule the kept sets were measured with). ``--shape WxH`` resizes every photo to
that frame (aspect changed, nothing cut away), so a recipe that crops the centre loses the leaf's ends, as it
would on a real 4:3 camera's photos. Accuracy is at P(mildew) 0.5 and at the threshold the checkpoint carries.
"""

from __future__ import annotations

import argparse
import csv
import random
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from greenhouse_vision.datasets.leaves import LeafRecord, index_images, read_image  # noqa: E402

CLASSES = {"negative": ["healthy"], "positive": ["powdery_mildew"]}
DEFAULT_SOURCE = ROOT.parent / "shared" / "data" / "cherry-leaves-sample" / "labels.csv"


def split_per_class(records: list[LeafRecord], per_class: int, seed: int) -> tuple[list, list]:
    """Per class, whole groups in a seeded order until ``per_class`` photos train; the rest are held out."""
    rng = random.Random(seed)
    train, held_out = [], []
    for label in (0, 1):
        groups = defaultdict(list)
        for record in records:
            if record.label == label:
                groups[record.group].append(record)
        names = sorted(groups)
        rng.shuffle(names)
        taken = 0
        for name in names:
            (train if taken < per_class else held_out).extend(groups[name])
            taken += len(groups[name]) if taken < per_class else 0
    return train, held_out


def write_csv(path: Path, records: list[LeafRecord], shape: tuple[int, int] | None, folder: Path) -> Path:
    """``path,label,group`` with absolute paths; with ``shape`` (width, height) each photo is resized into
    ``folder`` first."""
    import cv2

    rows = []
    for index, record in enumerate(records):
        source = Path(record.path).resolve()
        if shape is not None:
            target = folder / f"{index:05d}_{source.stem}.png"
            image = cv2.resize(read_image(source), shape, interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(target), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            source = target
        rows.append((str(source), CLASSES["positive" if record.label else "negative"][0], record.group))
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "label", "group"])
        writer.writerows(rows)
    return path


def package_recipe(config: str, train_csv: Path, test_csv: Path, out: Path, sets: list[str]) -> dict:
    """``gv-train`` with ``config`` on the training photos, then ``gv-evaluate --classifier`` on the held-out."""
    from greenhouse_vision.trainers.mildew import classify_images
    from greenhouse_vision.trainers.runner import train

    began = time.perf_counter()
    overrides = [f"data.source={train_csv}", f"output_dir={out}", "trainer.enable_progress_bar=false", *sets]
    metrics = train(config, overrides)
    result = classify_images(metrics["best_checkpoint"], test_csv, progress=False)["metrics"]
    return {
        "accuracy": result["accuracy"],
        "accuracy_at_threshold": result["accuracy_at_val_threshold"],
        "threshold": result["val_threshold"],
        "roc_auc": result["roc_auc"],
        "seconds": time.perf_counter() - began,
        "epochs": metrics["epochs"],
    }


def _tensors(records, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    import cv2

    mean = np.array([0.485, 0.456, 0.406], np.float32)
    std = np.array([0.229, 0.224, 0.225], np.float32)
    images = []
    for record in records:
        image = cv2.resize(read_image(record.path), (size, size), interpolation=cv2.INTER_AREA)
        images.append(((image.astype(np.float32) / 255 - mean) / std).transpose(2, 0, 1))
    return torch.from_numpy(np.stack(images)), torch.tensor([r.label for r in records])


def plain_loop(train_csv: Path, test_csv: Path, size: int, epochs: int, seed: int) -> dict:
    """What a user writes in 40 lines: the whole photo resized, flips, AdamW with a cosine, the last epoch kept."""
    import timm

    from greenhouse_vision.trainers.metrics import binary_at

    began = time.perf_counter()
    torch.manual_seed(seed)
    train_x, train_y = _tensors(index_images(train_csv, CLASSES), size)
    test_records = index_images(test_csv, CLASSES)
    test_x, test_y = _tensors(test_records, size)
    model = timm.create_model("mobilenetv3_small_100", pretrained=False, num_classes=2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    steps = epochs * (len(train_x) // 16)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=1e-3, total_steps=max(1, steps))
    generator = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        model.train()
        order = torch.randperm(len(train_x), generator=generator)
        for start in range(0, len(order) - 15, 16):
            index = order[start : start + 16]
            images = train_x[index]
            flip = torch.rand(len(index), generator=generator) < 0.5
            images = torch.where(flip[:, None, None, None], images.flip(-1), images)
            flip = torch.rand(len(index), generator=generator) < 0.5
            images = torch.where(flip[:, None, None, None], images.flip(-2), images)
            loss = torch.nn.functional.cross_entropy(model(images), train_y[index])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            scheduler.step()
    model.eval()
    with torch.inference_mode():
        scores = torch.cat([model(test_x[i : i + 32]).softmax(1)[:, 1] for i in range(0, len(test_x), 32)])
    from torchmetrics.functional.classification import binary_auroc

    return {
        "accuracy": binary_at(scores, test_y, 0.5)["accuracy"],
        "roc_auc": float(binary_auroc(scores, test_y)),
        "seconds": time.perf_counter() - began,
        "epochs": epochs,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", action="append", help="a labelled folder or labels.csv (repeatable)")
    parser.add_argument("--train-per-class", type=int, default=75, help="training photos per class")
    parser.add_argument("--shape", default=None, help="resize every photo to WxH first (e.g. 320x240)")
    parser.add_argument("--config", default=str(ROOT / "configs" / "mildew" / "cherry_sample.yaml"))
    parser.add_argument("--set", action="append", default=[], help="an override for the package's config")
    parser.add_argument("--loop-epochs", type=int, default=30)
    parser.add_argument("--image-size", type=int, default=256, help="the plain loop's input size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-loop", action="store_true", help="train the package's recipe only")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    shape = None if args.shape is None else tuple(int(v) for v in args.shape.lower().split("x"))
    sources = args.source or [str(DEFAULT_SOURCE)]
    rows = []
    for source in sources:
        if not Path(source).exists():
            parser.error(f"--source {source} does not exist")
        records = index_images(source, CLASSES)
        train_records, held_out = split_per_class(records, args.train_per_class, args.seed)
        if not held_out:
            parser.error(f"{source}: --train-per-class {args.train_per_class} leaves no photo held out")
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            (tmp / "photos").mkdir()
            train_csv = write_csv(tmp / "train.csv", train_records, shape, tmp / "photos")
            test_csv = write_csv(tmp / "held_out.csv", held_out, shape, tmp / "photos")
            package = package_recipe(args.config, train_csv, test_csv, tmp / "runs", args.set)
            loop = (
                None
                if args.skip_loop
                else plain_loop(train_csv, test_csv, args.image_size, args.loop_epochs, args.seed)
            )
        rows.append((source, len(train_records), len(held_out), package, loop))
    print(
        f"\ntorch {torch.__version__}, {args.threads} threads; photos {args.shape or 'as they are'}; "
        f"config {Path(args.config).name} {' '.join(args.set)}"
    )
    print(
        "| source | train | held out | package acc @0.5 | @its threshold | ROC-AUC | s | plain loop acc | ROC-AUC | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for source, n_train, n_held, package, loop in rows:
        plain = (
            "– | – | –" if loop is None else f"{loop['accuracy']:.4f} | {loop['roc_auc']:.4f} | {loop['seconds']:.0f}"
        )
        print(
            f"| {Path(source).name} | {n_train} | {n_held} | {package['accuracy']:.4f} | "
            f"{package['accuracy_at_threshold']:.4f} ({package['threshold']:.2f}) | {package['roc_auc']:.4f} | "
            f"{package['seconds']:.0f} | {plain} |"
        )


if __name__ == "__main__":
    main()

import csv
import logging
from collections import Counter

import numpy as np
import pytest

from greenhouse_vision.datasets.augment import AugmentConfig, standard_suite, strong_suite
from greenhouse_vision.datasets.leaves import (
    LeafImages,
    LeafRecord,
    balance,
    check_image_size,
    class_counts,
    index_images,
    split_records,
    square_resize,
)
from greenhouse_vision.datasets.synthetic.leaves import SyntheticLeafSpec, render_leaf_image, write_synthetic_leaves

CLASSES = {"negative": ["healthy"], "positive": ["powdery_mildew"]}


def _toy(negatives=40, positives=8, per_group=2):
    records = [LeafRecord(f"n{i}.jpg", 0, f"gn{i // per_group}") for i in range(negatives)]
    records += [LeafRecord(f"p{i}.jpg", 1, f"gp{i // per_group}") for i in range(positives)]
    return records


def test_split_is_stratified_group_disjoint_and_deterministic():
    records = _toy(400, 80)
    parts = split_records(records, (0.75, 0.15, 0.10), seed=1)
    assert sum(map(len, parts)) == len(records)
    groups = [{r.group for r in part} for part in parts]
    assert not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    for part, share in zip(parts, (0.75, 0.15, 0.10)):
        counts = Counter(r.label for r in part)
        assert abs(counts[0] - share * 400) <= 2 and abs(counts[1] - share * 80) <= 2
    again = split_records(records, (0.75, 0.15, 0.10), seed=1)
    assert parts == again
    assert split_records(records, (0.75, 0.15, 0.10), seed=2) != parts


def test_variant_counts_follow_their_rules():
    records = _toy(40, 8)
    under = class_counts({"x": balance(records, "undersample", seed=0)})["x"]
    assert under == {"negative": 8, "positive": 8, "strong": 0}
    dup = balance(records, "duplicate", seed=0)
    assert class_counts({"x": dup})["x"] == {"negative": 40, "positive": 40, "strong": 0}
    assert Counter(s.record.path for s in dup if s.record.label == 1).most_common()[-1][1] == 5  # 40 / 8 each
    aug = balance(records, "augment", seed=0)
    counts = class_counts({"x": aug})["x"]
    assert counts["positive"] == 8 * 7 and counts["negative"] == 40
    strong_negatives = sum(1 for s in aug if s.strong and s.record.label == 0)
    assert strong_negatives == round(40 * 6 / 7)
    assert sum(1 for s in aug if s.strong and s.record.label == 1) == 8 * 6
    with pytest.raises(ValueError, match="valid variants.*undersample"):
        balance(records, "oversample")
    with pytest.raises(ValueError, match="both classes"):
        balance([r for r in records if r.label == 0], "duplicate")


def test_image_size_multiple_of_32():
    assert check_image_size(1056) == 1056
    with pytest.raises(ValueError, match="multiple of 32"):
        check_image_size(1000)


def test_square_resize_centre_crops():
    image = np.zeros((60, 100, 3), np.uint8)
    image[:, 20:80] = 255  # the centre 60×60 square is white
    out = square_resize(image, 32)
    assert out.shape == (32, 32, 3) and out.min() == 255
    with pytest.raises(ValueError, match="RGB"):
        square_resize(np.zeros((10, 10), np.uint8), 32)


def test_augmentations_keep_shape_and_dtype():
    image = render_leaf_image(SyntheticLeafSpec(image_size=64), 0)[0]
    for suite in (standard_suite(AugmentConfig()), strong_suite(AugmentConfig(p_invert=1.0, p_sepia=1.0))):
        out = suite(image=image)["image"]
        assert out.shape == image.shape and out.dtype == np.uint8


def _write_folder(root, healthy=6, mildew=4, size=48):
    import cv2

    spec = SyntheticLeafSpec(image_size=size)
    for name, count, offset in (("healthy", healthy, 0), ("powdery_mildew", mildew, 100)):
        (root / name).mkdir(parents=True, exist_ok=True)
        for i in range(count):
            cv2.imwrite(str(root / name / f"{i}.png"), render_leaf_image(spec, offset + i)[0])
    return root


def test_index_folder_csv_and_bad_inputs(tmp_path, caplog):
    root = _write_folder(tmp_path / "leaves")
    (root / "healthy" / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with caplog.at_level(logging.WARNING):
        records = index_images(root, CLASSES)
    assert len(records) == 10 and "skipped 1 unreadable" in caplog.text
    assert Counter(r.label for r in records) == {0: 6, 1: 4}

    with pytest.raises(ValueError, match="unknown class folders.*'rust'"):
        (root / "rust").mkdir()
        index_images(root, CLASSES)
    (root / "rust").rmdir()
    (root / "empty_healthy").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        index_images(root, {"negative": ["healthy", "empty_healthy"], "positive": ["powdery_mildew"]})
    (root / "empty_healthy").rmdir()

    only = tmp_path / "only"
    _write_folder(only, healthy=3, mildew=0)
    (only / "powdery_mildew").rmdir()
    with pytest.raises(ValueError, match="both classes, found only negative"):
        index_images(only, CLASSES)

    table = tmp_path / "labels.csv"
    with table.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "label", "group"])
        writer.writerows(
            [["leaves/healthy/0.png", "healthy", "a"], ["leaves/powdery_mildew/0.png", "powdery_mildew", "b"]]
        )
    assert [r.group for r in index_images(table, CLASSES)] == ["a", "b"]
    bad = tmp_path / "bad.csv"
    bad.write_text("file,label\nx.png,healthy\n")
    with pytest.raises(ValueError, match=r"missing columns \['path'\]"):
        index_images(bad, CLASSES)


def test_dataset_tensors_and_mid_epoch_failure(tmp_path, caplog):
    root = _write_folder(tmp_path / "leaves", healthy=2, mildew=2)
    records = index_images(root, CLASSES)
    (root / "healthy" / "0.png").write_bytes(b"corrupted after indexing")
    dataset = LeafImages(records, 32)
    with caplog.at_level(logging.WARNING):
        images = [dataset[i] for i in range(len(dataset))]
    assert all(image.shape == (3, 32, 32) for image, _ in images)
    assert "using the next sample" in caplog.text


def test_synthetic_leaves_written_once(tmp_path):
    spec = SyntheticLeafSpec(count=8, image_size=64, views_per_leaf=2)
    labels = write_synthetic_leaves(tmp_path, spec, progress=False)
    rows = list(csv.DictReader(labels.open()))
    assert len(rows) == 8 and {r["label"] for r in rows} <= {"healthy", "powdery_mildew"}
    assert rows[0]["group"] == rows[1]["group"]  # two views of one leaf
    mtime = labels.stat().st_mtime_ns
    write_synthetic_leaves(tmp_path, spec, progress=False)
    assert labels.stat().st_mtime_ns == mtime
    a, label_a, _ = render_leaf_image(spec, 3)
    b, label_b, _ = render_leaf_image(spec, 3)
    assert np.array_equal(a, b) and label_a == label_b


def test_cherry_sample_indexes_and_splits_by_leaf():
    from tests.conftest import SHARED_DATA

    labels = SHARED_DATA / "cherry-leaves-sample" / "labels.csv"
    if not labels.is_file():
        pytest.skip("../shared/data/cherry-leaves-sample is not here")
    records = index_images(labels, CLASSES)
    assert Counter(r.label for r in records) == {0: 150, 1: 150}
    parts = split_records(records, (0.75, 0.15, 0.10), seed=0)
    groups = [{r.group for r in part} for part in parts]
    assert not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    image = LeafImages(parts[2], 256)[0][0]
    assert image.shape == (3, 256, 256)

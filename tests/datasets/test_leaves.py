import csv
import logging
from collections import Counter
from dataclasses import FrozenInstanceError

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
    resize_image,
    split_records,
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


def test_centre_crop_resize_centre_crops():
    image = np.zeros((60, 100, 3), np.uint8)
    image[:, 20:80] = 255  # the centre 60×60 square is white
    out = resize_image(image, 32, "centre_crop")
    assert out.shape == (32, 32, 3) and out.min() == 255
    with pytest.raises(ValueError, match="RGB"):
        resize_image(np.zeros((10, 10), np.uint8), 32, "centre_crop")


def test_augmentations_keep_shape_and_dtype():
    image = render_leaf_image(SyntheticLeafSpec(image_size=64), 0)[0]
    for suite in (standard_suite(AugmentConfig()), strong_suite(AugmentConfig(p_invert=1.0, p_sepia=1.0))):
        out = suite(image=image)["image"]
        assert out.shape == image.shape and out.dtype == np.uint8


def test_every_probability_reaches_its_own_transform():
    from dataclasses import fields

    names = [f.name for f in fields(AugmentConfig) if f.name.startswith("p_")]
    config = AugmentConfig(**{name: (index + 1) / 100 for index, name in enumerate(names)})  # all different
    expected = {
        "HorizontalFlip": "p_hflip",
        "VerticalFlip": "p_vflip",
        "Affine": "p_affine",
        "HueSaturationValue": "p_hsv",
    }
    strong = {
        "Defocus": "p_defocus", "RandomFog": "p_fog", "GaussNoise": "p_noise",
        "RandomBrightnessContrast": "p_brightness_contrast", "HueSaturationValue": "p_strong_hsv",
        "ColorJitter": "p_color_jitter", "RGBShift": "p_rgb_shift", "ChannelShuffle": "p_channel_shuffle",
        "ChannelDropout": "p_channel_dropout", "InvertImg": "p_invert", "ToSepia": "p_sepia",
    }  # fmt: skip
    for suite, table in ((standard_suite(config), expected), (strong_suite(config), strong)):
        got = {type(t).__name__: t.p for t in suite.transforms}
        assert got == {name: getattr(config, field) for name, field in table.items()}
    assert sorted([*expected.values(), *strong.values()]) == sorted(names)  # every probability is used


def test_the_geometry_is_symmetric_and_the_strong_suite_stronger():
    import cv2

    config = AugmentConfig(shift=0.08, rotate_deg=12.0)
    affine = next(t for t in standard_suite(config).transforms if type(t).__name__ == "Affine")
    args = affine.get_transform_init_args()
    assert args["rotate"] == (-12.0, 12.0) and args["border_mode"] == cv2.BORDER_CONSTANT
    assert args["translate_percent"] == {"x": (-0.08, 0.08), "y": (-0.08, 0.08)}
    mild = next(t for t in standard_suite().transforms if type(t).__name__ == "HueSaturationValue")
    hsv = next(t for t in strong_suite().transforms if type(t).__name__ == "HueSaturationValue")
    for limit in ("hue_shift_limit", "sat_shift_limit", "val_shift_limit"):
        low, high = getattr(mild, limit)
        strong_low, strong_high = getattr(hsv, limit)
        assert low == -high and strong_low == -strong_high and strong_high > high  # "stronger HSV shifts"


def test_every_transform_runs_when_certain():
    from dataclasses import fields

    image = render_leaf_image(SyntheticLeafSpec(image_size=64), 1)[0]
    certain = AugmentConfig(**{f.name: 1.0 for f in fields(AugmentConfig) if f.name.startswith("p_")})
    for suite in (standard_suite(certain), strong_suite(certain)):
        for transform in suite.transforms:  # each alone: a bad parameter raises here, not once in 20 epochs
            out = transform(image=image)["image"]
            assert out.shape == image.shape and out.dtype == np.uint8, type(transform).__name__
    dropped = next(t for t in strong_suite(certain).transforms if type(t).__name__ == "ChannelDropout")
    out = dropped(image=image)["image"]
    assert sum(int(out[..., c].max() == 0) for c in range(3)) >= 1  # one channel dropped to black


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"p_sepia": 1.05}, "augment.p_sepia is a probability"),
        ({"p_hflip": -0.1}, "augment.p_hflip is a probability"),
        ({"shift": 0.5}, "augment.shift"),
        ({"rotate_deg": -5.0}, "augment.rotate_deg"),
        ({"rotate_deg": 181.0}, "augment.rotate_deg"),
        ({"shift": -0.01}, "augment.shift"),
    ],
)
def test_augment_config_says_which_setting_is_wrong(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AugmentConfig(**kwargs)
    with pytest.raises(FrozenInstanceError):  # a config is validated once: it cannot change after
        AugmentConfig().p_fog = 2.0


def test_the_augmentation_table_in_the_docs_is_what_the_suites_do():
    """docs/training.md's table: every transform of both suites, in order, its probability field and default, and
    every strength it lists (albumentations' own reading of the arguments)."""
    import ast
    import re
    from pathlib import Path

    docs = Path(__file__).resolve().parents[2] / "docs" / "training.md"
    rows = [
        [cell.strip() for cell in line.strip().strip("|").split("|")]
        for line in docs.read_text().splitlines()
        if line.startswith("| standard |") or line.startswith("| strong |")
    ]
    config = AugmentConfig()
    for name, suite in (("standard", standard_suite(config)), ("strong", strong_suite(config))):
        table = [row for row in rows if row[0] == name]
        assert [row[1] for row in table] == [type(t).__name__ for t in suite.transforms]
        for (_, _, probability, strength), transform in zip(table, suite.transforms):
            field, default = re.fullmatch(r"`(p_\w+)` ([\d.]+)", probability).groups()
            assert getattr(config, field) == float(default) == transform.p
            args = transform.get_transform_init_args()
            for key, value in re.findall(r"(\w+)=(\([^)]*\)|[\d.]+)", strength):
                got = args[key]
                got = [got["x"], got["y"]] if isinstance(got, dict) else [got]
                for one in got:
                    assert np.allclose(one, ast.literal_eval(value)), (name, type(transform).__name__, key)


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


# ------------------------------------------------------------------ known answers the mutation run asked for


def _paths(samples, label=None):
    return Counter(s.record.path for s in samples if label is None or s.record.label == label)


def test_undersample_keeps_every_positive_once_and_distinct_seeded_negatives():
    records = _toy(40, 8)
    samples = balance(records, "undersample", seed=3)
    assert _paths(samples, 1) == Counter(f"p{i}.jpg" for i in range(8))
    negatives = _paths(samples, 0)
    assert len(negatives) == 8 and set(negatives.values()) == {1}
    assert balance(records, "undersample", seed=3) == samples
    assert _paths(balance(records, "undersample", seed=4), 0) != negatives
    assert [s.record.label for s in samples] == [1] * 8 + [0] * 8  # positives first
    # fewer negatives than positives: every negative, every positive, none repeated
    few = balance(_toy(5, 8), "undersample", seed=0)
    assert class_counts({"x": few})["x"] == {"negative": 5, "positive": 8, "strong": 0}
    assert set(_paths(few).values()) == {1}


def test_duplicate_repeats_positives_as_evenly_as_possible():
    records = _toy(40, 7)
    samples = balance(records, "duplicate", seed=0)
    assert _paths(samples, 0) == Counter(f"n{i}.jpg" for i in range(40))  # every negative once
    positives = _paths(samples, 1)
    assert sum(positives.values()) == 40 and len(positives) == 7
    assert sorted(positives.values()) == [5, 5, 6, 6, 6, 6, 6]  # 40 = 7 · 5 + 5: five positives get a 6th copy
    assert balance(records, "duplicate", seed=1) != samples  # which five is seeded
    # as many positives as negatives or more: the records once each, positives first
    even = balance(_toy(6, 6), "duplicate", seed=0)
    assert [s.record.path for s in even] == [f"p{i}.jpg" for i in range(6)] + [f"n{i}.jpg" for i in range(6)]
    more = balance(_toy(3, 6), "duplicate", seed=0)
    assert set(_paths(more).values()) == {1} and len(more) == 9


def test_augment_marks_strong_copies_as_configured():
    records = _toy(10, 3)
    samples = balance(records, "augment", seed=0, strong_copies=2, strong_negative_fraction=0.3)
    negatives = [s for s in samples if s.record.label == 0]
    assert len(negatives) == 10 and sum(s.strong for s in negatives) == 3
    assert [s.record.path for s in negatives] == [f"n{i}.jpg" for i in range(10)]  # each negative once
    for i in range(3):
        copies = [s.strong for s in samples if s.record.path == f"p{i}.jpg"]
        assert copies == [False, True, True]  # once plain, then strong_copies strong ones
    none = balance(records, "augment", seed=0, strong_copies=0, strong_negative_fraction=0.0)
    assert len(none) == 13 and not any(s.strong for s in none)
    assert sum(s.strong for s in balance(records, "augment", seed=5, strong_negative_fraction=1.0)) == 10 + 3 * 6


def test_split_fractions_are_normalised_and_checked():
    records = _toy(40, 8, per_group=1)
    assert split_records(records, (3, 1), seed=0) == split_records(records, (0.75, 0.25), seed=0)
    parts = split_records(records, (3, 1), seed=0)
    assert [Counter(r.label for r in p) for p in parts] == [Counter({0: 30, 1: 6}), Counter({0: 10, 1: 2})]
    (whole,) = split_records(records, (1.0,), seed=0)
    assert sorted(r.path for r in whole) == sorted(r.path for r in records)
    # ties go to the earlier part: two equal halves of one two-image group each → the first part gets the first
    pair = [LeafRecord("a.jpg", 0, "g"), LeafRecord("b.jpg", 0, "g"), LeafRecord("c.jpg", 1, "h")]
    first, second = split_records(pair, (0.5, 0.5), seed=0)
    assert {r.path for r in first} == {"a.jpg", "b.jpg", "c.jpg"} and second == []
    assert split_records(pair, (0.0, 1.0), seed=0)[0] == []
    for bad in ((), (0.5, -0.1), (0.0, 0.0)):
        with pytest.raises(ValueError, match="non-negative with a positive sum"):
            split_records(records, bad)


def test_a_group_follows_its_majority_label():
    # group "m" has two positives and one negative: it counts as positive and stays whole
    records = [LeafRecord(f"n{i}.jpg", 0, f"n{i}") for i in range(8)]
    records += [LeafRecord("m0.jpg", 1, "m"), LeafRecord("m1.jpg", 1, "m"), LeafRecord("m2.jpg", 0, "m")]
    records += [LeafRecord("p.jpg", 1, "p")]
    parts = split_records(records, (0.5, 0.5), seed=0)
    holder = [i for i, part in enumerate(parts) if any(r.group == "m" for r in part)]
    assert len(holder) == 1 and sum(r.group == "m" for r in parts[holder[0]]) == 3
    # the positives (groups m: 3 images, p: 1) are split as two groups, one each side; the 8 negatives 4 / 4
    assert sorted(sum(r.group in ("m", "p") for r in part) for part in parts) == [1, 3]
    assert sorted(sum(r.group.startswith("n") for r in part) for part in parts) == [4, 4]


def test_class_counts_of_records_and_samples():
    from greenhouse_vision.datasets.leaves import Sample

    records = _toy(3, 2)
    report = class_counts({"train": [Sample(records[0], strong=True), Sample(records[3])], "val": records})
    assert report == {
        "train": {"negative": 1, "positive": 1, "strong": 1},
        "val": {"negative": 3, "positive": 2, "strong": 0},
    }


def test_image_size_bounds():
    assert check_image_size(32) == 32
    for bad in (0, -32, 16, 48):
        with pytest.raises(ValueError, match=f"positive multiple of 32, got {bad}"):
            check_image_size(bad)


def _solid_folder(root, colours):
    """One constant-colour PNG per (r, g, b) in ``colours`` (label = index % 2)."""
    import cv2

    records = []
    for i, colour in enumerate(colours):
        path = root / f"{i}.png"
        image = np.empty((40, 64, 3), np.uint8)
        image[...] = colour
        cv2.imwrite(str(path), image[..., ::-1])  # OpenCV writes BGR
        records.append(LeafRecord(str(path), i % 2, str(i)))
    return records


def test_dataset_normalises_with_its_mean_and_std_in_rgb_order(tmp_path):
    colours = [(255, 0, 128), (10, 200, 60)]
    records = _solid_folder(tmp_path, colours)  # 40×64 photos: letterboxed to 20×32 in rows 6–25 of 32
    mean, std = (0.1, 0.3, 0.6), (0.5, 0.25, 0.125)
    dataset = LeafImages(records, 32, mean=mean, std=std)
    for index, colour in enumerate(colours):
        image, label = dataset[index]
        assert label == index % 2 and image.shape == (3, 32, 32)
        want = [(c / 255 - m) / s for c, m, s in zip(colour, mean, std)]
        np.testing.assert_allclose(image[:, 16, 7].numpy(), want, rtol=1e-6)
        assert float(image[:, 6:26].std(dim=(1, 2)).max()) < 1e-6  # a constant colour stays constant
        pad = [-m / s for m, s in zip(mean, std)]  # black padding above and below, normalised like any pixel
        np.testing.assert_allclose(image[:, :6].amax(dim=(1, 2)).numpy(), pad, rtol=1e-6)
        np.testing.assert_allclose(image[:, 26:].amin(dim=(1, 2)).numpy(), pad, rtol=1e-6)
    stretched = LeafImages(records, 32, mean=mean, std=std, resize="stretch")[0][0]
    assert float(stretched.std(dim=(1, 2)).max()) < 1e-6  # the whole square is photo
    assert dataset.labels() == [0, 1] and len(dataset) == 2
    assert dataset.load(0).shape == (32, 32, 3) and dataset.load(0).dtype == np.uint8
    default = LeafImages(records[:1], 32)[0][0]
    from greenhouse_vision.datasets.leaves import IMAGENET_MEAN, IMAGENET_STD

    np.testing.assert_allclose(
        default[:, 16, 0].numpy(),
        [(c / 255 - m) / s for c, m, s in zip(colours[0], IMAGENET_MEAN, IMAGENET_STD)],
        rtol=1e-6,
    )


def test_standard_then_strong_only_where_a_sample_says_so(tmp_path):
    from greenhouse_vision.datasets.leaves import Sample

    records = _solid_folder(tmp_path, [(100, 100, 100)] * 2)
    calls = []

    def suite(name, value):
        def apply(image):
            calls.append(name)
            out = image.copy()
            out[..., 0] = value if name == "standard" else out[..., 0] // 2  # strong halves what standard wrote
            return {"image": out}

        return apply

    samples = [Sample(records[0]), Sample(records[1], strong=True)]
    dataset = LeafImages(
        samples, 32, standard=suite("standard", 200), strong=suite("strong", 0), mean=(0,) * 3, std=(1,) * 3
    )
    plain = dataset[0][0]
    assert calls == ["standard"] and plain[0, 16, 16] == pytest.approx(200 / 255)
    calls.clear()
    strong = dataset[1][0]
    assert calls == ["standard", "strong"] and strong[0, 16, 16] == pytest.approx(100 / 255)
    assert strong[1, 16, 16] == pytest.approx(100 / 255)  # other channels untouched
    # a strong sample without a strong suite gets the standard one only
    calls.clear()
    LeafImages(samples, 32, standard=suite("standard", 200))[1]
    assert calls == ["standard"]


def test_an_unreadable_sample_is_replaced_by_the_next_one_wrapping_round(tmp_path, caplog):
    records = _solid_folder(tmp_path, [(255, 0, 0), (0, 255, 0), (0, 0, 255)])
    dataset = LeafImages(records, 32, mean=(0,) * 3, std=(1,) * 3)
    Path = type(tmp_path)
    Path(records[1].path).write_bytes(b"broken")
    with caplog.at_level(logging.WARNING):
        image, label = dataset[1]
    assert label == 0 and image[2, 16, 16] == pytest.approx(1.0)  # sample 2: blue, label 2 % 2 = 0
    assert "using the next sample" in caplog.text
    Path(records[2].path).write_bytes(b"broken")
    image, label = dataset[2]  # 2 and then 0 (wrapping round; 1 is broken too, never reached)
    assert label == 0 and image[0, 16, 16] == pytest.approx(1.0)  # sample 0: red
    image, label = dataset[1]  # 1 → 2 → 0
    assert image[0, 16, 16] == pytest.approx(1.0)
    Path(records[0].path).write_bytes(b"broken")
    with pytest.raises(RuntimeError, match="no readable image in the dataset"):
        dataset[0]


def test_imagenet_statistics_and_the_default_split():
    from greenhouse_vision.datasets.leaves import IMAGENET_MEAN, IMAGENET_STD

    # torchvision's ImageNet statistics, which timm's and torchvision's pretrained weights expect
    assert IMAGENET_MEAN == (0.485, 0.456, 0.406) and IMAGENET_STD == (0.229, 0.224, 0.225)
    records = _toy(40, 20, per_group=1)
    assert split_records(records) == split_records(records, (0.75, 0.15, 0.10), seed=0)
    assert [len(p) for p in split_records(records)] == [45, 9, 6]


def test_variant_names_compare_by_value():
    records = _toy(10, 2)
    for variant in ("undersample", "duplicate", "augment"):
        built = "".join(list(variant))  # an equal string that is not the interned literal (e.g. read from YAML)
        assert balance(records, built, seed=0) == balance(records, variant, seed=0)


def test_records_and_samples_are_immutable_and_hashable():
    import dataclasses

    from greenhouse_vision.datasets.leaves import Sample

    record = LeafRecord("a.jpg", 1, "g")
    assert len({record, LeafRecord("a.jpg", 1, "g")}) == 1
    assert len({Sample(record), Sample(record), Sample(record, strong=True)}) == 2
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.label = 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        Sample(record).strong = True


def test_balance_is_seeded_with_zero_by_default():
    records = _toy(40, 7)  # not a multiple: duplicate draws the remainder
    for variant in ("undersample", "duplicate", "augment"):
        assert balance(records, variant) == balance(records, variant, seed=0)
        assert balance(records, variant) != balance(records, variant, seed=1)


def test_class_names_and_sources_are_checked(tmp_path, caplog):
    from greenhouse_vision.datasets.leaves import check_image_source

    root = _write_folder(tmp_path / "leaves", healthy=3, mildew=2)
    for classes in ({"negative": ["healthy"]}, {**CLASSES, "unsure": ["x"]}):
        with pytest.raises(ValueError, match="classes must map 'negative' and 'positive'"):
            index_images(root, classes)
    one_name = index_images(root, {"negative": "healthy", "positive": "powdery_mildew"})  # a name, not a list
    assert Counter(r.label for r in one_name) == {0: 3, 1: 2}
    for name in ("photo.bmp", "photo.jpg", "noext"):
        path = tmp_path / name
        path.write_bytes(b"x")
        kind = "suffix-less" if name == "noext" else path.suffix
        with pytest.raises(ValueError, match=f"{name} is a {kind} file, not a labels .csv"):
            check_image_source(path)
    check_image_source(root)  # a folder is fine
    check_image_source(tmp_path / "labels.CSV")  # not there yet: index_images says so
    with pytest.raises(FileNotFoundError, match="does not exist"):
        index_images(tmp_path / "nowhere", CLASSES)
    # the warning counts the unreadable files and names the first of them
    (root / "healthy" / "a_broken.png").write_bytes(b"junk")
    (root / "healthy" / "b_broken.png").write_bytes(b"junk")
    with caplog.at_level(logging.WARNING):
        records = index_images(root, CLASSES)
    assert len(records) == 5
    assert "skipped 2 unreadable images of 7 (e.g. " in caplog.text and "a_broken.png)" in caplog.text
    assert len(index_images(root, CLASSES, verify=False)) == 7  # without verification the headers are not read


def _powder_a_centre_crop_loses(image: np.ndarray) -> float:
    """The share of an image's white (powder-like) pixels outside its central square."""
    white = image.min(axis=2) > 190
    white = white.T if white.shape[0] > white.shape[1] else white
    height, width = white.shape
    margin = (width - height) // 2
    lost = white[:, :margin].sum() + white[:, width - margin :].sum()
    return lost / max(1, white.sum())


def test_synthetic_leaves_come_in_several_aspects_with_disease_at_the_border():
    spec = SyntheticLeafSpec(count=40, image_size=96)
    shapes = {render_leaf_image(spec, i)[0].shape for i in range(40)}
    assert {(96, 96, 3), (72, 96, 3), (54, 96, 3), (96, 72, 3)} <= shapes  # square, 4:3, 16:9 and portrait
    for aspect in (4 / 3, 3 / 4):
        border = SyntheticLeafSpec(image_size=128, positive_fraction=1.0, aspects=(aspect,), border_fraction=1.0)
        centred = SyntheticLeafSpec(image_size=128, positive_fraction=1.0, aspects=(aspect,), border_fraction=0.0)
        at_border = [_powder_a_centre_crop_loses(render_leaf_image(border, i)[0]) for i in range(12)]
        in_middle = [_powder_a_centre_crop_loses(render_leaf_image(centred, i)[0]) for i in range(12)]
        assert np.median(at_border) > 0.3 and np.median(in_middle) < 0.1, (at_border, in_middle)
    with pytest.raises(ValueError, match="aspects are width / height ratios"):
        SyntheticLeafSpec(aspects=())
    with pytest.raises(ValueError, match="border_fraction is a probability"):
        SyntheticLeafSpec(border_fraction=1.5)


def test_two_data_loader_workers_never_repeat_each_others_augmentations(tmp_path):
    """Each worker seeds the suites from its own seed: the same photo drawn by worker 0 and by worker 1 gets other
    noise (seeded alike, the two would agree pixel for pixel), and a second pass repeats the first exactly."""
    import albumentations as A
    import torch

    records = _solid_folder(tmp_path, [(120, 120, 120)] * 4)
    noise = A.Compose([A.GaussNoise(std_range=(0.1, 0.2), p=1.0)])
    dataset = LeafImages([records[0]] * 4, 32, standard=noise, mean=(0,) * 3, std=(1,) * 3, seed=3)

    def one_pass():
        torch.manual_seed(0)
        loader = torch.utils.data.DataLoader(dataset, batch_size=1, num_workers=2)
        return [images[0] for images, _ in loader]

    first = one_pass()
    assert not torch.equal(first[0], first[1])  # items 0 and 1: workers 0 and 1
    assert all(torch.equal(a, b) for a, b in zip(first, one_pass()))

import json
from pathlib import Path

import pytest

from greenhouse_vision.trainers.runner import load_run_config
from greenhouse_vision.trainers.runner import train as run_training

pytestmark = pytest.mark.slow  # trains, exports or times models

ROOT = Path(__file__).resolve().parents[2]
MILDEW_CONFIGS = sorted((ROOT / "configs" / "mildew").glob("*.yaml"))


@pytest.fixture(scope="module")
def leaves(tmp_path_factory):
    from greenhouse_vision.datasets.synthetic.leaves import SyntheticLeafSpec, write_synthetic_leaves

    root = tmp_path_factory.mktemp("leaves")
    return write_synthetic_leaves(root, SyntheticLeafSpec(count=48, image_size=64), progress=False)


def _tiny(tmp_path, leaves, *extra):
    return [
        f"output_dir={tmp_path}",
        f"data.source={leaves}",
        "data.image_size=64",
        "data.batch_size=4",
        "data.num_workers=0",
        "trainer.accelerator=cpu",
        "trainer.devices=1",
        "trainer.enable_progress_bar=false",
        "trainer.num_sanity_val_steps=0",
        *extra,
    ]


@pytest.mark.parametrize("config", MILDEW_CONFIGS, ids=lambda p: p.name)
def test_fast_dev_run_every_mildew_config(config, tmp_path, leaves):
    metrics = run_training(config, _tiny(tmp_path, leaves, "trainer.fast_dev_run=true"))
    assert metrics["global_step"] == 1
    assert {"test/test/accuracy", "test/test/roc_auc", "test/test/false_negative_rate"} <= set(metrics["test"])
    assert 0.0 <= metrics["test"]["test/test/accuracy_at_val_threshold"] <= 1.0


@pytest.mark.parametrize("variant", ["undersample", "duplicate", "augment"])
def test_variants_report_class_counts(tmp_path, leaves, variant):
    config = ROOT / "configs" / "mildew" / "quick.yaml"
    metrics = run_training(
        config,
        _tiny(
            tmp_path,
            leaves,
            f"data.variant={variant}",
            "trainer.max_epochs=1",
            "trainer.limit_train_batches=2",
            f"data.consensus={leaves}",
        ),
    )
    run = Path(metrics["run_dir"])
    counts = json.loads((run / "class_counts.json").read_text())
    train, balanced = counts["train"], counts[f"train ({variant})"]
    if variant == "undersample":
        assert balanced["negative"] == balanced["positive"] == min(train["negative"], train["positive"])
    elif variant == "duplicate":
        assert balanced["positive"] == balanced["negative"] == train["negative"]
    else:
        assert balanced["positive"] == 7 * train["positive"] and balanced["negative"] == train["negative"]
    assert (run / "checkpoints" / "best.ckpt").is_file()
    assert "test/consensus/accuracy" in metrics["test"]


def test_mildew_bad_configs(tmp_path, leaves):
    config = ROOT / "configs" / "mildew" / "quick.yaml"
    with pytest.raises(ValueError, match="multiple of 32"):
        load_run_config(config, ["data.image_size=100"])
    with pytest.raises(ValueError, match="valid variants"):
        load_run_config(config, ["data.variant=smote"])
    with pytest.raises(ValueError, match="unknown classifier.*valid classifiers"):
        run_training(config, _tiny(tmp_path, leaves, "model.name=vgg16", "trainer.fast_dev_run=true"))


def test_evaluate_classifier_cli(tmp_path, leaves, capsys):
    from greenhouse_vision import evaluate

    config = ROOT / "configs" / "mildew" / "quick.yaml"
    metrics = run_training(config, _tiny(tmp_path, leaves, "trainer.max_epochs=1", "trainer.limit_train_batches=2"))
    out = tmp_path / "eval.json"
    code = evaluate.main(
        ["--classifier", metrics["best_checkpoint"], "--images", str(leaves), "--json", str(out), "--no-progress"]
    )
    assert code == 0
    result = json.loads(out.read_text())
    assert result["metrics"]["count"] == 48 and len(result["images"]) == 48
    assert "| accuracy |" in capsys.readouterr().out
    assert evaluate.main(["--classifier", metrics["best_checkpoint"]]) == 2


@pytest.mark.parametrize("workers", [0, 2])
def test_one_seed_fixes_a_mildew_run_bit_for_bit(tmp_path, leaves, workers):
    """Two trainings with one seed end on the same weights, exactly: the augmentation's own generators (which
    `seed_everything` does not reach), the shuffling, the balancing and the data-loader workers all follow the
    seed; another seed gives other weights (the check can fail)."""
    import torch

    config = ROOT / "configs" / "mildew" / "quick.yaml"

    def weights(seed, run):
        overrides = _tiny(
            tmp_path / run,
            leaves,
            f"seed={seed}",
            f"data.num_workers={workers}",
            "data.variant=augment",
            "data.augment.p_noise=1.0",  # a transform that draws from albumentations' generator at every image
            "trainer.max_epochs=2",
            "trainer.limit_train_batches=3",
            "trainer.limit_val_batches=1",
        )
        metrics = run_training(config, overrides)
        return torch.load(metrics["last_checkpoint"], map_location="cpu", weights_only=False)["state_dict"]

    first, second, other = weights(0, "a"), weights(0, "b"), weights(1, "c")
    assert first.keys() == second.keys()
    for key in first:
        assert torch.equal(first[key], second[key]), key
    assert any(not torch.equal(first[k], other[k]) for k in first if first[k].is_floating_point())


def test_a_small_set_refits_on_train_and_validation_for_the_selected_epochs(tmp_path, leaves):
    import torch

    config = ROOT / "configs" / "mildew" / "quick.yaml"
    extra = ("trainer.max_epochs=3", "trainer.limit_train_batches=2", "data.variant=duplicate")
    metrics = run_training(config, _tiny(tmp_path / "refit", leaves, *extra))
    run = Path(metrics["run_dir"])
    selected = torch.load(run / "checkpoints" / "selected.ckpt", map_location="cpu", weights_only=False)
    best = torch.load(run / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=False)
    report = metrics["refit"]
    from greenhouse_vision.trainers.selection import choose_epoch

    first = json.loads((run / "class_counts.json").read_text())
    curve, photos = report["validation_curve"], first["val"]["negative"] + first["val"]["positive"]
    assert len(curve) == 3 and report["epochs"] == choose_epoch(curve, "max", photos) + 1
    assert report["epochs"] >= selected["epoch"] + 1 and best["epoch"] == report["epochs"]  # (saved after the last)
    assert report["photos"] == 48
    # 48 photos: validation holds a handful of each class, far below 200, so the threshold stays 0.5, and says so
    assert metrics["val"]["val/threshold_moved"] == 0.0 and metrics["val"]["val/threshold"] == 0.5
    assert (
        best["hyper_parameters"]["decision_threshold"] == 0.5 and "fewer than 200 of each" in report["threshold_reason"]
    )
    counts = json.loads((run / "refit" / "class_counts.json").read_text())
    assert counts["train + val"]["negative"] == first["train"]["negative"] + first["val"]["negative"]
    assert counts["test"] == first["test"]  # the test split is never trained on
    assert not any(
        torch.equal(best["state_dict"][k], selected["state_dict"][k])
        for k in best["state_dict"]
        if k.endswith("conv_stem.weight")
    )
    assert "test/test/accuracy" in metrics["test"]

    plain = run_training(config, _tiny(tmp_path / "plain", leaves, *extra, "data.refit=false"))
    assert plain["refit"] is None and not (Path(plain["run_dir"]) / "checkpoints" / "selected.ckpt").exists()
    from greenhouse_vision.datasets.synthetic.leaves import SyntheticLeafSpec, write_synthetic_leaves

    balanced = write_synthetic_leaves(tmp_path / "balanced", SyntheticLeafSpec(48, 64, 0.5), progress=False)
    allowed = run_training(config, _tiny(tmp_path / "moved", balanced, *extra, "data.threshold_min_per_class=2"))
    val = json.loads((Path(allowed["run_dir"]) / "class_counts.json").read_text())["val"]
    assert min(val["negative"], val["positive"]) >= 2 and allowed["val"]["val/threshold_moved"] == 1.0
    folder = Path(allowed["run_dir"]) / "checkpoints"
    chosen = torch.load(folder / "selected.ckpt", map_location="cpu", weights_only=False)["hyper_parameters"]
    refitted = torch.load(folder / "best.ckpt", map_location="cpu", weights_only=False)["hyper_parameters"]
    assert refitted["decision_threshold"] == chosen["decision_threshold"] == allowed["refit"]["decision_threshold"]
    assert "chosen on validation" in allowed["refit"]["threshold_reason"]


def test_cross_validation_chooses_the_epoch_count_and_reports_its_spread(tmp_path, leaves):
    from greenhouse_vision.datasets.synthetic.leaves import SyntheticLeafSpec, write_synthetic_leaves

    balanced = write_synthetic_leaves(tmp_path / "balanced", SyntheticLeafSpec(48, 64, 0.5), progress=False)
    config = ROOT / "configs" / "mildew" / "quick.yaml"
    extra = ("trainer.max_epochs=3", "trainer.limit_train_batches=2", "data.variant=duplicate", "data.folds=3")
    metrics = run_training(config, _tiny(tmp_path / "cv", balanced, *extra))
    cv = metrics["refit"]["cross_validation"]
    assert cv["folds"] == 3 and len(cv["per_fold"]) == 3 and len(cv["mean_curve"]) == 3
    assert cv["mean"] == pytest.approx(sum(cv["per_fold"]) / 3)
    assert cv["mean_curve"][cv["epoch"] - 1] == max(cv["mean_curve"]) and metrics["refit"]["epochs"] == cv["epoch"]
    assert metrics["val"]["val/accuracy_cv_mean"] == cv["mean"] and metrics["best_score"] == cv["mean"]
    run = Path(metrics["run_dir"])
    assert (run / "checkpoints" / "best.ckpt").is_file() and not (run / "checkpoints" / "selected.ckpt").exists()
    assert all((run / "folds" / f"fold{k}").is_dir() for k in range(3))
    # the folds partition train + validation: every such photo is validated exactly once
    pooled = json.loads((run / "refit" / "class_counts.json").read_text())["train + val"]
    folds = [json.loads((run / "folds" / f"fold{k}" / "class_counts.json").read_text()) for k in range(3)]
    for label in ("negative", "positive"):
        assert sum(f["val"][label] for f in folds) == pooled[label]
        assert all(f["train"][label] + f["val"][label] == pooled[label] for f in folds)  # trained on the rest
    assert "test/test/accuracy" in metrics["test"]
    with pytest.raises(ValueError, match="data.folds is 0"):
        load_run_config(config, ["data.folds=1"])
    with pytest.raises(ValueError, match="needs data.refit true or null"):
        load_run_config(config, ["data.folds=3", "data.refit=false"])


def test_last_ckpt_is_the_last_epoch_even_when_the_best_was_the_first(tmp_path, leaves):
    """val/threshold stays 0.5 on a handful of validation photos: as a monitor it never improves after epoch 0, so
    best.ckpt is epoch 0 while last.ckpt must still be the last epoch (a resume then loses nothing)."""
    import torch

    config = ROOT / "configs" / "mildew" / "quick.yaml"
    extra = ("trainer.max_epochs=4", "trainer.limit_train_batches=2", "data.refit=false")
    metrics = run_training(config, _tiny(tmp_path, leaves, *extra, "checkpoint.monitor=val/threshold"))
    folder = Path(metrics["run_dir"]) / "checkpoints"
    load = lambda name: torch.load(folder / name, map_location="cpu", weights_only=False)
    assert load("best.ckpt")["epoch"] == 0 and load("last.ckpt")["epoch"] == 3
    assert load("last.ckpt")["global_step"] == metrics["global_step"] == 8


def test_the_data_module_resizes_every_split_as_configured(leaves):
    from greenhouse_vision.trainers.mildew import MildewDataModule

    config = load_run_config(
        ROOT / "configs" / "mildew" / "quick.yaml", [f"data.source={leaves}", "data.resize=stretch"]
    )
    datamodule = MildewDataModule(config.data)
    datamodule.setup("fit")
    splits = (datamodule.train_set, datamodule.val_set, datamodule.test_set)
    assert [s.resize for s in splits] == ["stretch"] * 3

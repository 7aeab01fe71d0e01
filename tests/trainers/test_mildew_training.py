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

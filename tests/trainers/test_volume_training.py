import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import yaml

from greenhouse_vision import evaluate, train
from greenhouse_vision.trainers.checkpoints import read_checkpoint
from greenhouse_vision.trainers.runner import load_run_config
from greenhouse_vision.trainers.runner import train as run_training
from greenhouse_vision.trainers.tasks import load_model
from tests.trainers.tiny import TINY

ROOT = Path(__file__).resolve().parents[2]
VOLUME_CONFIGS = sorted((ROOT / "configs" / "volume").glob("*.yaml"))


def _tiny(tmp_path, *extra):
    return [f"output_dir={tmp_path}", *TINY, *extra]


@pytest.mark.slow
@pytest.mark.parametrize("config", VOLUME_CONFIGS, ids=lambda p: p.name)
def test_fast_dev_run_every_volume_config(config, tmp_path):
    metrics = run_training(config, _tiny(tmp_path, "trainer.fast_dev_run=true"))
    assert metrics["global_step"] == 1
    assert any(key.endswith("/mrve") for key in metrics["test"])
    assert all(v == v for v in metrics["test"].values()), "no NaN metrics"


def _two_epochs(tmp_path):
    return _tiny(tmp_path, "trainer.max_epochs=2", "trainer.log_every_n_steps=1")


class _Kill(RuntimeError):
    pass


class _KillAtSecondEpoch(L.Callback):
    """Stands in for a killed job: dies once the first epoch's checkpoints are on disk."""

    def on_train_epoch_start(self, trainer, module):
        if trainer.current_epoch == 1:
            raise _Kill("simulated kill")


@pytest.mark.slow
def test_run_folder_checkpoints_and_resume(tmp_path):
    config = ROOT / "configs" / "volume" / "pointnet2.yaml"
    whole = run_training(config, _two_epochs(tmp_path / "whole"))
    run = Path(whole["run_dir"])
    for name in ("config.yaml", "metrics.json", "checkpoints/best.ckpt", "checkpoints/last.ckpt"):
        assert (run / name).is_file(), name
    assert list(run.glob("events.out.tfevents.*"))
    saved = json.loads((run / "metrics.json").read_text())
    assert saved["global_step"] == whole["global_step"] == 6  # 48 crops / 16 per batch × 2 epochs
    assert {"val/mrve", "val/total_rve", "val/mae_cm3"} <= set(saved["val"])
    with pytest.raises(_Kill):
        run_training(config, _two_epochs(tmp_path / "killed"), callbacks=[_KillAtSecondEpoch()])
    killed = next((tmp_path / "killed").glob("volume/*/*"))
    assert not (killed / "metrics.json").exists()
    resumed = run_training(None, [], resume=killed)
    assert resumed["run_dir"] == str(killed)
    assert resumed["global_step"] == whole["global_step"] and resumed["epochs"] == whole["epochs"]
    # The schedule continued: the final learning rate equals the uninterrupted run's.
    lr = lambda path: read_checkpoint(path)["lr_schedulers"][0]["_last_lr"]
    assert lr(killed / "checkpoints" / "last.ckpt") == pytest.approx(lr(run / "checkpoints" / "last.ckpt"))
    # ... and so did the data order, augmentation and dropout (RNG states travel in the checkpoint): the resumed
    # run is the uninterrupted one, weights and metrics alike
    weights = lambda path: read_checkpoint(path)["state_dict"]
    for key, value in weights(run / "checkpoints" / "last.ckpt").items():
        torch.testing.assert_close(weights(killed / "checkpoints" / "last.ckpt")[key], value, rtol=0, atol=0)
    assert resumed["val"] == whole["val"] and resumed["best_score"] == whole["best_score"]
    assert resumed["test"] == whole["test"]


@pytest.mark.slow
def test_checkpoint_loads_and_rejects_other_models(tmp_path):
    config = ROOT / "configs" / "volume" / "pointnet2.yaml"
    metrics = run_training(config, _tiny(tmp_path, "trainer.max_epochs=1"))
    best = metrics["best_checkpoint"]
    model = load_model(best).network
    with torch.no_grad():
        assert model(torch.rand(2, 30, 3) * 0.05 + torch.tensor([0, 0, 1.0]))["volume"].shape == (2,)
    with pytest.raises(ValueError, match="different model.*preset"):
        run_training(
            config, _tiny(tmp_path, "trainer.fast_dev_run=true", "model.preset=large", f"model.checkpoint_path={best}")
        )
    # test-time rolls change inference only: fine-tuning with another value is allowed, other arguments are not
    tuned = run_training(
        config,
        _tiny(tmp_path, "trainer.fast_dev_run=true", "model.args.test_rotations=2", f"model.checkpoint_path={best}"),
    )
    assert tuned["global_step"] == 1
    with pytest.raises(ValueError, match="different model.*dropout"):
        run_training(
            config,
            _tiny(tmp_path, "trainer.fast_dev_run=true", "model.args.dropout=0.5", f"model.checkpoint_path={best}"),
        )
    out = tmp_path / "compare.json"
    args = ["--synthetic", "noisy_segment", "--count", "6", "--methods", f"ransac,pointnet2={best}"]
    assert evaluate.main([*args, "--json", str(out), "--no-progress"]) == 0
    methods = json.loads(out.read_text())["methods"]
    assert set(methods) == {"ransac", "pointnet2"} and methods["pointnet2"]["count"] == 6
    assert methods["pointnet2"]["mean_iou"] is None and methods["pointnet2"]["mrve"] is not None
    # --test-rotations overrides the checkpoint's test-time rolls (an inference setting)
    assert evaluate.main([*args, "--json", str(out), "--no-progress", "--test-rotations", "3"]) == 0
    assert json.loads(out.read_text())["methods"]["pointnet2"]["count"] == 6
    assert load_model(best, test_rotations=3).network.test_rotations == 3
    with pytest.raises(ValueError, match="test_rotations must be ≥ 1"):
        load_model(best, test_rotations=0)
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable PyTorch checkpoint"):
        load_model(junk)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_model(tmp_path / "missing.ckpt")


def test_bad_configs_and_resume(tmp_path, capsys):
    config = ROOT / "configs" / "volume" / "pointnet2.yaml"
    with pytest.raises(ValueError, match="unknown key.*'epochs'.*valid keys"):
        load_run_config(config, ["trainer.epochs=3"])
    with pytest.raises(ValueError, match="unknown task"):
        load_run_config(config, ["task=segmentation"])
    with pytest.raises(ValueError, match="unknown regressor.*pointnet2_volume"):
        run_training(config, _tiny(tmp_path, "model.name=ransac", "trainer.fast_dev_run=true"))
    with pytest.raises(ValueError, match="model.args"):
        run_training(config, _tiny(tmp_path, "model.args={wings: 2}", "trainer.fast_dev_run=true"))
    empty = tmp_path / "empty_run"
    empty.mkdir()
    (empty / "config.yaml").write_text(config.read_text())
    assert train.main(["--resume", str(empty)]) == 2
    assert "no checkpoints/last.ckpt" in capsys.readouterr().err
    assert train.main(["--resume", str(tmp_path / "nowhere")]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_real_crops_without_volume_name_the_file(tmp_path):
    from greenhouse_vision.datasets.crops import Crop, save_crop

    crops = tmp_path / "crops"
    for i in range(4):
        save_crop(crops / f"c{i}.npz", Crop(points=0.05 * torch.rand(40, 3).numpy() + [0, 0, 1.0], volume=1e-4))
    save_crop(crops / "unlabelled.npz", Crop(points=0.05 * torch.rand(40, 3).numpy() + [0, 0, 1.0]))
    config = ROOT / "configs" / "volume" / "pointnet2.yaml"
    with pytest.raises(ValueError, match="unlabelled.npz.*volume"):
        run_training(config, _tiny(tmp_path, f"data.crops.train=[{crops}]", "trainer.fast_dev_run=true"))


# the hybrid too: DDP refuses a model with parameters that get no gradient (a head that is built but unused)
@pytest.mark.slow
@pytest.mark.parametrize("name", ["pointnet2", "hybrid_realsense"])
def test_two_process_ddp_on_cpu(tmp_path, name):
    config = ROOT / "configs" / "volume" / f"{name}.yaml"
    overrides = _tiny(tmp_path) + [
        "trainer.devices=2",
        "trainer.strategy=ddp",
        "data.synthetic.train_count=96",  # 48 per rank: 3 batches of 16
        "trainer.max_steps=3",
        "trainer.max_epochs=1",
        "trainer.limit_val_batches=1",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    run_dir = tmp_path / "ddp_run"
    result = subprocess.run(
        [sys.executable, "train.py", "--config", str(config), "--run-dir", str(run_dir), "--set", *overrides],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["global_step"] == 3
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["trainer"]["strategy"] == "ddp"
    assert "GLOBAL_RANK: 1, MEMBER: 2/2" in result.stderr + result.stdout


@pytest.mark.slow
def test_real_crop_directory_is_split_by_object_and_tested(tmp_path):
    from greenhouse_vision.datasets.crops import save_crop
    from greenhouse_vision.datasets.synthetic import named_set
    from greenhouse_vision.datasets.synthetic.sets import generate_crop

    crops = tmp_path / "crops"
    spec = named_set("realsense_segment")
    for i in range(60):
        crop = generate_crop(spec, 5, i)
        crop.object_id = f"fruit{i // 2}"  # two frames per fruit
        save_crop(crops / f"c{i:03d}.npz", crop)
    config = ROOT / "configs" / "volume" / "pointnet2.yaml"
    overrides = _tiny(tmp_path, f"data.crops.root={crops}", "data.synthetic.enabled=false", "trainer.max_epochs=1")
    metrics = run_training(config, overrides)
    assert set(metrics["test"]) >= {"test/crops/mrve", "test/crops/total_rve"}
    assert not any(key.startswith("test/noisy_segment") for key in metrics["test"])


@pytest.mark.slow
def test_the_test_sets_report_interval_coverage_and_the_run_keeps_its_calibration(tmp_path, caplog):
    from greenhouse_vision.calibration_files import load_calibrations

    overrides = _tiny(tmp_path, "data.synthetic.val_count=60", "data.synthetic.test_count=16")
    metrics = run_training(ROOT / "configs" / "volume" / "pointnet2.yaml", overrides)
    # every epoch's validation: intervals calibrated on half of the split, scored on the other half
    assert 0.0 <= metrics["val"]["val/coverage90"] <= 1.0 and metrics["val"]["val/interval_width"] > 0
    coverage = {k: v for k, v in metrics["test"].items() if k.endswith("/coverage90")}
    assert coverage and all(0.0 <= v <= 1.0 for v in coverage.values())
    assert all(metrics["test"][k.replace("coverage90", "interval_width")] > 0 for k in coverage)
    calibrations, extra = load_calibrations(Path(metrics["run_dir"]) / "calibration.json")
    (calibration,) = calibrations.values()
    assert calibration.method == "pointnet2_volume" and calibration.count == 60
    assert extra == {"data": "validation split"}
    # the shipped config's uncertainty head: its predicted scale is one of the calibration's features
    assert {"log_distance", "log_points", "log_volume", "log_scale"} >= set(calibration.features) >= {"log_scale"}
    # the domain it was calibrated (and trained) on, as the network saw it: no point count (its subsample fixes it)
    assert set(calibration.domain) == {"distance_m", "noise_mm", "extent_mm"}
    # fruit centres at 0.25–1.5 m (stereo) and 0.3–2.0 m (time-of-flight crops): the ranges as the crops read them
    assert 0.15 < calibration.domain["distance_m"][0] < calibration.domain["distance_m"][1] < 2.3
    # the best checkpoint carries the same calibration: load(ckpt) and its ONNX export give error bars by themselves
    import logging

    from greenhouse_vision import load
    from greenhouse_vision.export.onnx_export import from_checkpoint

    best = Path(metrics["run_dir"]) / "checkpoints" / "best.ckpt"
    trained = load_model(best)
    assert trained.calibration == calibration.to_dict()
    assert from_checkpoint(best).metadata["calibration"] == calibration.to_dict()
    crop = np.random.default_rng(0).normal(0, 0.01, (200, 3)) + [0, 0, 0.6]
    (result,) = load(best).predict(crop)
    assert result.lower_cm3 < result.calibrated_cm3 < result.upper_cm3
    (by_file,) = load(best, calibration=Path(metrics["run_dir"]) / "calibration.json").predict(crop)
    assert by_file.lower_cm3 == pytest.approx(result.lower_cm3) and by_file.upper_cm3 == pytest.approx(result.upper_cm3)
    rolls = trained.network.test_rotations
    with caplog.at_level(logging.WARNING):  # other rolls than it was calibrated with: left out, with a warning
        assert load_model(best, test_rotations=rolls + 1).calibration is None
    assert f"is for {rolls} test-time rolls, not {rolls + 1}" in caplog.text
    assert load_model(best, test_rotations=rolls).calibration == calibration.to_dict()


def test_each_model_trains_on_crops_padded_as_inference_will_feed_it():
    from greenhouse_vision.trainers.volume import build

    for name, padding in (("pointnet2", "repeat"), ("hybrid_realsense", "mask")):
        small = ["data.synthetic.train_count=4", "data.synthetic.val_count=4"]
        config = load_run_config(ROOT / "configs" / "volume" / f"{name}.yaml", [*TINY, *small])
        task, datamodule = build(config)
        assert datamodule.padding == padding == task.model.padding
        datamodule.setup("fit")
        assert datamodule.train_set.padding == datamodule.val_set.padding == padding

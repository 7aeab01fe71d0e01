"""Run folders never mix, lose or misreport a run; impossible inputs are refused (each case failed before)."""

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from greenhouse_vision.datasets import Crop, load_crop, save_crop
from greenhouse_vision.datasets.annotators import agreement, read_annotations
from greenhouse_vision.datasets.rgbd import read_truth
from greenhouse_vision.datasets.volume import check_crops
from greenhouse_vision.preprocess import units_problem
from greenhouse_vision.trainers.run_folder import AtomicCheckpointIO, RunFolderError, RunLock, resume_checkpoint
from greenhouse_vision.trainers.runner import load_run_config
from greenhouse_vision.trainers.runner import train as run_training
from tests.trainers.tiny import TINY as BASE

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "volume" / "pointnet2.yaml"
TINY = [*BASE, "trainer.max_epochs=2", "model.args.test_rotations=1"]


def _fruit(seed=0, scale=1.0, count=60) -> np.ndarray:
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return (np.array([0.0, 0.0, 0.8]) + 0.03 * direction) * scale


# ---- the lock ------------------------------------------------------------------------------------------------


def test_a_second_run_into_a_live_or_finished_folder_is_refused(tmp_path):
    folder = tmp_path / "X"
    with RunLock(folder, resuming=False):
        holder = json.loads((folder / "run.lock").read_text())
        assert holder["pid"] == os.getpid()
        with pytest.raises(RunFolderError, match=f"another run is using {folder}.*pid {os.getpid()}"):
            RunLock(folder, resuming=False).__enter__()
        with RunLock(folder, resuming=False, primary=False):  # the other ranks of the same DDP run share it
            pass
        (folder / "config.yaml").write_text("task: volume\n")
    assert not (folder / "run.lock").exists()
    with pytest.raises(RunFolderError, match="already holds a run.*--resume"):
        RunLock(folder, resuming=False).__enter__()
    assert not (folder / "run.lock").exists()  # a refused run leaves nothing behind
    with RunLock(folder, resuming=True):
        pass


def test_a_killed_runs_lock_is_taken_over_only_by_a_resume(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    folder = tmp_path / "X"
    folder.mkdir()
    import socket

    record = {"pid": int(dead.stdout), "host": socket.gethostname(), "started": "2026-12-15 00:00:00"}
    (folder / "run.lock").write_text(json.dumps(record))
    with pytest.raises(RunFolderError, match="stopped without finishing.*--resume"):
        RunLock(folder, resuming=False).__enter__()
    with RunLock(folder, resuming=True):
        assert json.loads((folder / "run.lock").read_text())["pid"] == os.getpid()
    other_host = {**record, "host": "another-machine"}
    (folder / "run.lock").write_text(json.dumps(other_host))
    with pytest.raises(RunFolderError, match="another-machine.*delete"):
        RunLock(folder, resuming=True).__enter__()


def _try_lock(folder, start, release, results, together):
    import threading

    import greenhouse_vision.trainers.run_folder as module

    def meet(*args):  # every process that decides to take over waits here for the others that do: the race, wide
        try:
            together.wait(timeout=2)
        except threading.BrokenBarrierError:
            pass

    module.log.warning = meet
    start.wait()
    try:
        with RunLock(folder, resuming=True):
            results.put("held")
            release.wait()
    except RunFolderError:
        results.put("refused")


def test_a_stale_lock_is_taken_over_by_one_of_many_resumes_at_once(tmp_path):
    """Four resumes released together on one stale run.lock, each that decides to take it over waiting for the
    others that do (the race made wide): exactly one holds it (read-then-truncate let all four)."""
    import multiprocessing
    import socket

    context = multiprocessing.get_context("spawn")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    record = {"pid": int(dead.stdout), "host": socket.gethostname(), "started": "2026-12-15 00:00:00"}
    for trial in range(2):
        folder = tmp_path / f"X{trial}"
        folder.mkdir()
        (folder / "run.lock").write_text(json.dumps(record))
        start, release, results, together = context.Event(), context.Event(), context.Queue(), context.Barrier(4)
        args = (folder, start, release, results, together)
        workers = [context.Process(target=_try_lock, args=args) for _ in range(4)]
        for worker in workers:
            worker.start()
        start.set()
        outcomes = sorted(results.get(timeout=60) for _ in workers)
        release.set()
        for worker in workers:
            worker.join(timeout=60)
        assert outcomes == ["held", "refused", "refused", "refused"], outcomes
        assert not (folder / "run.lock").exists()  # the holder removed it when it finished


# ---- checkpoints ---------------------------------------------------------------------------------------------


def test_checkpoints_are_written_whole_or_not_at_all(tmp_path, monkeypatch):
    target = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "epoch": 1}, target)
    before = target.read_bytes()

    def dies_half_way(self, checkpoint, path, storage_options=None):
        Path(path).write_bytes(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt("killed while saving")

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(3)}}, target)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no partial file left


def test_resume_falls_back_past_a_truncated_last_checkpoint(tmp_path, caplog):
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    good = {"state_dict": {}, "hyper_parameters": {"model": {}, "task": "volume"}}
    torch.save(good, folder / "best.ckpt")
    (folder / "last.ckpt").write_bytes(torch.save.__doc__.encode()[:100])  # what a kill during a save leaves
    with caplog.at_level(logging.WARNING):
        assert resume_checkpoint(tmp_path / "run") == folder / "best.ckpt"
    assert "skipped unreadable last.ckpt" in caplog.text
    (folder / "best.ckpt").write_bytes(b"")
    with pytest.raises(ValueError, match="no readable checkpoint.*last.ckpt.*best.ckpt"):
        resume_checkpoint(tmp_path / "run")


# ---- whole runs ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished")
    return run_training(CONFIG, [f"output_dir={out}", *TINY])


@pytest.mark.slow
def test_run_dir_holding_a_finished_run_refuses_an_independent_run(finished_run, tmp_path):
    folder = Path(finished_run["run_dir"])
    config_before = (folder / "config.yaml").read_bytes()
    with pytest.raises(RunFolderError, match="already holds a run"):
        run_training(CONFIG, [f"output_dir={tmp_path}", *TINY, "optim.lr=0.0005"], run_dir=folder)
    assert (folder / "config.yaml").read_bytes() == config_before


@pytest.mark.slow
def test_failed_resume_leaves_the_folder_as_it_was(finished_run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(finished_run["run_dir"], copy)
    before = {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="cannot resume.*another model.*left as it was"):
        run_training(None, ["model.preset=large"], resume=copy)
    after = {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert after == before


@pytest.mark.slow
def test_a_copied_run_resumed_tests_its_own_best_and_records_relative_paths(finished_run, tmp_path):
    copy = tmp_path / "copied_run"
    shutil.copytree(finished_run["run_dir"], copy)
    resumed = run_training(None, [], resume=copy)  # nothing left to train: re-tests its own best
    saved = json.loads((copy / "metrics.json").read_text())
    assert saved["best_checkpoint"] == "checkpoints/best.ckpt" and saved["last_checkpoint"] == "checkpoints/last.ckpt"
    assert resumed["best_checkpoint"] == str(copy / "checkpoints" / "best.ckpt")
    assert saved["best_score"] == pytest.approx(finished_run["best_score"])
    assert saved["test"] == pytest.approx(finished_run["test"])


@pytest.mark.slow
def test_resume_through_the_latest_link_keeps_the_link(finished_run):
    latest = Path(finished_run["run_dir"]).parent / "latest"
    assert latest.is_symlink()
    run_training(None, [], resume=latest)
    assert latest.resolve() == Path(finished_run["run_dir"]).resolve()


def test_configs_that_cannot_finish_or_name_unknown_sets_fail_before_training():
    with pytest.raises(ValueError, match="would train forever"):
        load_run_config(CONFIG, ["trainer.max_epochs=-1"])
    with pytest.raises(ValueError, match="unknown synthetic set 'noisy_segmnt'"):
        load_run_config(CONFIG, ["data.synthetic.test_sets=[noisy_segmnt]"])
    with pytest.raises(ValueError, match="valid domains: \\['realistic', 'simple'\\]"):
        load_run_config(CONFIG, ["data.synthetic.domain=sim"])
    realistic = load_run_config(CONFIG, ["data.synthetic.realistic.mask=0.25"]).data.synthetic
    assert realistic.domain == "realistic" and realistic.realistic.mask == 0.25
    assert load_run_config(CONFIG, ["trainer.max_epochs=-1", "trainer.max_steps=10"]).trainer.max_steps == 10


# ---- impossible inputs ---------------------------------------------------------------------------------------


def test_crops_in_other_units_are_named(tmp_path, caplog):
    assert units_problem(_fruit()) is None
    assert "millimetres" in units_problem(_fruit(scale=1000))
    assert "smaller than any fruit" in units_problem(_fruit(scale=0.01))
    crops = [Crop(points=_fruit(i), volume=1e-4, path=f"m{i}.npz") for i in range(3)]
    crops.append(Crop(points=_fruit(9, scale=1000), volume=1e-4, path="in_mm.npz"))
    with caplog.at_level(logging.WARNING):
        kept = check_crops(crops)
    assert len(kept) == 3 and "in_mm.npz" in caplog.text and "millimetres" in caplog.text
    with pytest.raises(ValueError, match="in_mm.npz.*millimetres"):
        check_crops(crops, strict=True)


def test_evaluate_warns_about_units_survives_empty_crops_and_checks_outputs_first(tmp_path, caplog, capsys):
    from greenhouse_vision import evaluate

    folder = tmp_path / "crops"
    for i in range(3):
        save_crop(folder / f"ok{i}.npz", Crop(points=_fruit(i), volume=1.13e-4))
    save_crop(folder / "in_mm.npz", Crop(points=_fruit(5, scale=1000), volume=1.13e-4))
    save_crop(folder / "empty.npz", Crop(points=np.zeros((0, 3)), volume=1.13e-4))
    out = tmp_path / "out.json"
    with caplog.at_level(logging.WARNING):
        code = evaluate.main(["--data", str(folder), "--methods", "ransac", "--no-progress", "--json", str(out)])
    assert code == 0 and "in_mm.npz" in caplog.text and "millimetres" in caplog.text
    summary = json.loads(out.read_text())["methods"]["ransac"]
    assert summary["count"] == 5 and summary["found_rate"] <= 0.8  # the empty crop is a failed fit
    assert evaluate.main(["--data", str(folder), "--methods", "ransac", "--json", str(tmp_path)]) == 2
    assert "--json" in capsys.readouterr().err
    assert evaluate.main(["--data", str(tmp_path / "nowhere"), "--methods", "ransac"]) == 2


def test_non_positive_volumes_are_refused_naming_the_file_or_row(tmp_path):
    for bad in (0.0, -1e-4):
        path = save_crop(tmp_path / f"bad{bad}.npz", Crop(points=_fruit(), volume=bad))
        with pytest.raises(ValueError, match=rf"bad{bad}\.npz.*positive"):
            load_crop(path)
    truth = tmp_path / "truth.csv"
    truth.write_text("object_id,volume_cm3\nT1,110\nT2,-5\n")
    with pytest.raises(ValueError, match="row 3 .object T2.*positive"):
        read_truth(truth)


def test_export_refuses_an_opset_it_cannot_write(tmp_path):
    from greenhouse_vision.export.onnx_export import export_onnx

    with pytest.raises(ValueError, match="opset must be an integer from 13"):
        export_onnx(None, tmp_path / "m.onnx", opset=5)
    assert not (tmp_path / "m.onnx").exists()


def test_annotator_labels_are_normalised_and_conflicts_reported(tmp_path):
    path = tmp_path / "labels.csv"
    rows = ["image,annotator,label", "a.jpg,ann1,Mildew", "a.jpg,ann2, mildew"]
    rows += ["b.jpg,ann1,healthy", "b.jpg,ann2,HEALTHY"]
    path.write_text("\n".join(rows) + "\n")
    result = agreement(read_annotations(path))
    assert result.mean_agreement == 1.0
    path.write_text(path.read_text() + "b.jpg,ann2,healthy\n")
    with pytest.warns(UserWarning, match="1 repeated rows"):
        read_annotations(path)
    path.write_text(path.read_text() + "a.jpg,ann1,healthy\n")
    with pytest.raises(ValueError, match="'ann1' labelled 'a.jpg' twice.*row 2.*row 7"):
        read_annotations(path)


def test_runtime_names_unreadable_crop_files_and_warns_about_units(tmp_path):
    from greenhouse_vision.export.runtime import UnitsWarning, _as_crops

    truncated = tmp_path / "cut.npz"
    good = save_crop(tmp_path / "good.npz", Crop(points=_fruit()))
    truncated.write_bytes(good.read_bytes()[:50])
    (tmp_path / "empty.npz").write_bytes(b"")
    for name in ("cut.npz", "empty.npz"):
        with pytest.raises(ValueError, match=rf"{name} is not a readable crop"):
            _as_crops([tmp_path / name])
    assert len(_as_crops(str(good))) == 1 and len(_as_crops([str(good), str(good)])) == 2  # paths are paths
    in_mm = save_crop(tmp_path / "in_mm.npz", Crop(points=_fruit(scale=1000)))
    with pytest.warns(UnitsWarning, match="in_mm.npz.*millimetres"):
        _as_crops([good, in_mm])


@pytest.mark.slow
def test_early_stopping_and_a_csv_log_from_the_config(tmp_path):
    # min_delta far above any change: never an improvement, so patience 1 stops after the second validation
    extra = ["trainer.max_epochs=5", "early_stopping.enabled=true", "early_stopping.patience=1"]
    extra += ["early_stopping.min_delta=1000", "logging.csv=true"]
    metrics = run_training(CONFIG, [f"output_dir={tmp_path}", *TINY, *extra])
    assert metrics["epochs"] == 2 and metrics["global_step"] == 6
    assert (Path(metrics["run_dir"]) / "csv" / "metrics.csv").is_file()
    with pytest.raises(ValueError, match="patience must be ≥ 1"):
        load_run_config(CONFIG, ["early_stopping.patience=0"])

"""What ``train.py`` does: config → run folder, Lightning Trainer, fit (or resume), test, ``metrics.json``.

A run folder ``<output_dir>/<task>/<name>/<timestamp>/`` holds ``config.yaml`` (resolved), ``checkpoints/``
(``best.ckpt`` by the monitored metric, ``last.ckpt``), the TensorBoard event files and ``metrics.json``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from greenhouse_vision.resources import find_config
from greenhouse_vision.trainers import selection
from greenhouse_vision.trainers.checkpoints import read_checkpoint, store_calibration
from greenhouse_vision.trainers.config import (
    apply_overrides,
    config_digest,
    from_dict,
    read_yaml,
    save_config,
    to_dict,
)
from greenhouse_vision.trainers.run_folder import (
    AtomicCheckpointIO,
    RngState,
    RunLock,
    is_primary_process,
    resume_checkpoint,
)
from greenhouse_vision.trainers.tasks import TASKS, task_module

__all__ = ["TASKS", "load_run_config", "train", "RUN_DIR_ENV"]

# DDP child processes re-run train.py; they find their parent's run folder here.
RUN_DIR_ENV = "GREENHOUSE_RUN_DIR"


def load_run_config(path: str | Path, overrides: Sequence[str] = ()):
    """Read a training config, apply ``--set`` overrides and validate it against its task's schema."""
    path = find_config(path)
    data = apply_overrides(read_yaml(path), list(overrides))
    module = task_module(data.get("task", "volume"))
    return from_dict(module.CONFIG, data, where=path.name)


def _new_run_dir(config) -> Path:
    """A fresh ``<output_dir>/<task>/<name>/<timestamp>`` folder, created here (two runs started in the same second
    get two folders: ``mkdir`` is atomic)."""
    base = Path(config.output_dir) / config.task / config.name
    stamp = time.strftime("%Y%m%d-%H%M%S")
    candidate, suffix = base / stamp, 1
    while True:
        try:
            candidate.mkdir(parents=True, exist_ok=False)
            return candidate
        except FileExistsError:
            candidate, suffix = base / f"{stamp}-{suffix}", suffix + 1


def _metrics(trainer: L.Trainer, prefix: str) -> dict[str, float]:
    return {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith(prefix)}


def train(
    config_path: str | Path | None = None,
    overrides: Sequence[str] = (),
    resume: str | Path | None = None,
    run_dir: str | Path | None = None,
    callbacks: Sequence[L.Callback] = (),
) -> dict:
    """Train, test and write ``metrics.json``; returns the metrics.

    Args:
        config_path: a YAML config (ignored when resuming, which reads the run folder's own config).
        overrides: ``dotted.key=value`` strings, applied on top (also when resuming, e.g. to add epochs).
        resume: a run folder; training continues from its ``checkpoints/last.ckpt``, schedule included.
        run_dir: write the run here instead of a new timestamped folder (set it for torchrun / SLURM, where
            every rank must agree on one folder).
        callbacks: extra Lightning callbacks.
    """
    checkpoint = None
    if resume is not None:
        run_dir = Path(resume).resolve()  # `latest` is a link: resolve it, or the run would re-point it at itself
        if not (run_dir / "config.yaml").is_file():
            raise FileNotFoundError(f"--resume {resume}: no config.yaml there (not a run folder)")
        checkpoint = resume_checkpoint(run_dir)
        config_path = run_dir / "config.yaml"
    if config_path is None:
        raise ValueError("give a config file (or a run folder to resume)")
    config = load_run_config(config_path, overrides)  # the whole config is validated before anything is written
    module = task_module(config.task)
    if checkpoint is not None and getattr(module, "fold_count", lambda _: 0)(config) >= 2:
        raise ValueError(f"--resume {resume}: a cross-validated run (data.folds ≥ 2) cannot resume; start it again")

    inherited = os.environ.get(RUN_DIR_ENV)
    primary = is_primary_process(inherited is not None)
    try:  # an unwritable place is said before any data is made, not as a traceback after
        run_dir = Path(run_dir or inherited or _new_run_dir(config))
        run_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=run_dir, prefix=".gv-write-check-"):
            pass
    except OSError as error:
        where = error.filename or run_dir or config.output_dir
        raise ValueError(f"run folder {where} cannot be written ({error.strerror or error}); nothing was run") from None
    os.environ[RUN_DIR_ENV] = str(run_dir)
    try:
        with RunLock(run_dir, resuming=resume is not None, primary=primary):
            return _train(config, module, run_dir, checkpoint, callbacks)
    finally:
        if inherited is None:
            os.environ.pop(RUN_DIR_ENV, None)


def _train(config, module, run_dir: Path, checkpoint: Path | None, callbacks) -> dict:
    L.seed_everything(config.seed, workers=True)
    task, datamodule = module.build(config)
    if checkpoint is not None:
        _check_resumable(task, checkpoint, run_dir)  # before anything in the folder is rewritten
    logger = TensorBoardLogger(save_dir=str(run_dir), name="", version="", default_hp_metric=False)
    best = ModelCheckpoint(
        dirpath=run_dir / "checkpoints",
        filename="best",
        monitor=config.checkpoint.monitor,
        mode=config.checkpoint.mode,
        save_top_k=1,
        enable_version_counter=False,
        auto_insert_metric_name=False,
    )
    extra = []
    if config.checkpoint.save_last:  # every epoch: Lightning's save_last rewrites it only when best.ckpt is saved
        extra.append(
            ModelCheckpoint(
                dirpath=run_dir / "checkpoints",
                filename="last",
                save_top_k=1,
                every_n_epochs=1,
                save_on_train_epoch_end=True,
                enable_version_counter=False,
                auto_insert_metric_name=False,
            )
        )
    if config.early_stopping.enabled:
        stop = config.early_stopping
        monitor = stop.monitor or config.checkpoint.monitor
        extra.append(
            EarlyStopping(monitor, min_delta=stop.min_delta, patience=stop.patience, mode=config.checkpoint.mode)
        )
    loggers = [logger] + ([CSVLogger(save_dir=str(run_dir), name="csv", version="")] if config.logging.csv else [])
    history = selection.History((config.checkpoint.monitor,))  # the monitored curve, for a refit's epoch count
    trainer = L.Trainer(
        **config.trainer.kwargs(),
        default_root_dir=str(run_dir),
        logger=loggers,
        callbacks=[best, LearningRateMonitor(logging_interval="step"), RngState(), history, *extra, *callbacks],
        plugins=[AtomicCheckpointIO()],
    )
    if trainer.is_global_zero:
        save_config(config, run_dir)
        print(f"run folder: {run_dir}")
    began = time.perf_counter()
    folds = getattr(module, "fold_count", lambda _: 0)(config)
    cross_validation = None
    if folds >= 2:  # the folds choose the epoch count, the refit below trains the model
        cross_validation_selected, cross_validation = selection.cross_validate(config, module, run_dir)
        datamodule.setup("fit")
        name = config.checkpoint.monitor
        validation = {f"{name}_cv_mean": cross_validation["mean"], f"{name}_cv_std": cross_validation["std"]}
    else:
        trainer.fit(task, datamodule=datamodule, ckpt_path=checkpoint)
        validation = _metrics(trainer, "val/")
    train_seconds = time.perf_counter() - began
    # this run's own best, also when the folder was copied or moved (the restored callback may name the original)
    own_best = run_dir / "checkpoints" / "best.ckpt"
    tested_with = own_best if own_best.is_file() else None
    refit = None
    if cross_validation is not None:
        refit = selection.refit(config, module, datamodule, cross_validation_selected, run_dir)
        tested_with = own_best
    elif tested_with is not None and hasattr(module, "refit_plan"):
        selected = read_checkpoint(tested_with)
        curve = history.values[config.checkpoint.monitor]
        if checkpoint is None and curve and len(curve) == trainer.current_epoch:  # (a resumed run lacks its start)
            selected["curve"] = curve  # the plan chooses its epoch count from it
        refit = selection.refit(config, module, datamodule, selected, run_dir, tested_with)
    if refit is not None:
        trainer, task, datamodule, report = refit
        report["cross_validation"] = cross_validation
        train_seconds = time.perf_counter() - began
        trainer.test(task, datamodule=datamodule, verbose=False)  # the refitted weights, in memory
    else:
        report = None
        trainer.test(task, datamodule=datamodule, ckpt_path=tested_with, verbose=False)
    calibration = getattr(task, "calibration", None)  # the regressor's intervals, fitted on the validation split
    if calibration is not None and tested_with is not None and trainer.is_global_zero:
        store_calibration(tested_with, calibration)
    last = run_dir / "checkpoints" / "last.ckpt"
    metrics = {
        "run_dir": str(run_dir),
        "task": config.task,
        "config_digest": config_digest(config),
        "best_checkpoint": _relative(tested_with, run_dir),
        "best_score": cross_validation["mean"] if cross_validation else _best_score(best, tested_with),
        "monitor": config.checkpoint.monitor,
        "last_checkpoint": _relative(last, run_dir) if config.checkpoint.save_last and last.is_file() else None,
        "epochs": trainer.current_epoch,
        "global_step": trainer.global_step,
        "train_seconds": train_seconds,
        "val": validation,
        "test": _metrics(trainer, "test/"),
        "refit": report,
        "config": to_dict(config),
    }
    if trainer.is_global_zero:
        _write_atomically(run_dir / "metrics.json", json.dumps(metrics, indent=2))
        _link_latest(run_dir)
        print(_test_table(metrics["test"]))
        if cross_validation is not None:
            cv = cross_validation
            print(
                f"{cv['folds']}-fold cross-validation: {cv['monitor']} {cv['mean']:.4f} ± {cv['std']:.4f} "
                f"(folds {', '.join(f'{v:.4f}' for v in cv['per_fold'])}) at epoch {cv['epoch']}"
            )
        if report is not None:
            print(
                f"refit on train + validation ({report['photos']} photos) for {report['epochs']} epochs, the count "
                f"{'cross-validation' if cross_validation else 'the validation split'} chose; decision threshold "
                f"{report['decision_threshold']:.2f}: {report['threshold_reason']}"
            )
        print(f"metrics: {run_dir / 'metrics.json'}")
    # paths in metrics.json are relative to the run folder (it can be copied or moved); the caller gets them whole
    return {
        **metrics,
        "best_checkpoint": None if tested_with is None else str(tested_with),
        "last_checkpoint": None if metrics["last_checkpoint"] is None else str(last),
    }


def _check_resumable(task, checkpoint: Path, run_dir: Path) -> None:
    """The checkpoint's weights must fit the (possibly overridden) config's model."""
    state = read_checkpoint(checkpoint)
    task.on_load_checkpoint(state)
    try:
        task.load_state_dict(state["state_dict"])
    except RuntimeError as error:
        first = str(error).strip().splitlines()
        raise ValueError(
            f"cannot resume {run_dir} with these settings: its checkpoint {checkpoint.name} holds another model "
            f"({first[1].strip() if len(first) > 1 else first[0]}); the run folder was left as it was"
        ) from error


def _relative(path: Path | None, run_dir: Path) -> str | None:
    return None if path is None else str(Path(path).relative_to(run_dir))


def _best_score(callback: ModelCheckpoint, best_path: Path | None) -> float | None:
    """The monitored value of the best checkpoint: the callback's, else the one stored in that checkpoint."""
    if callback.best_model_score is not None and Path(callback.best_model_path or "") == best_path:
        return float(callback.best_model_score)
    if best_path is None:
        return None
    for key, state in (read_checkpoint(best_path).get("callbacks") or {}).items():
        if key.startswith("ModelCheckpoint") and state.get("best_model_score") is not None:
            return float(state["best_model_score"])
    return None


def _write_atomically(path: Path, text: str) -> None:
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text(text)
    os.replace(partial, path)


def _link_latest(run_dir: Path) -> None:
    """Point ``<run_dir>/../latest`` at this run (best effort: some filesystems have no symlinks)."""
    latest = run_dir.parent / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(run_dir.name, target_is_directory=True)
    except OSError:
        pass


def _test_table(test: dict[str, float]) -> str:
    """``test/<set>/<metric>`` values as a Markdown table, one row per test set."""
    rows: dict[str, dict[str, float]] = {}
    for key, value in test.items():
        _, name, metric = key.split("/", 2) if key.count("/") >= 2 else ("test", "test", key.split("/")[-1])
        rows.setdefault(name, {})[metric] = value
    if not rows:
        return "no test metrics"
    columns = list(dict.fromkeys(k for r in rows.values() for k in r))
    lines = ["| test set | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    lines += [
        f"| {n} | " + " | ".join(f"{r.get(c, float('nan')):.4f}" for c in columns) + " |" for n, r in rows.items()
    ]
    return "\n".join(lines)

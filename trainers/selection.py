"""Choosing how long to train on a small set, then training on all of it: cross-validation and the refit.

A task module that offers these (`trainers.mildew`: ``refit_plan``, ``fold_count``, ``build_fold``) gets, from
`trainers.runner`, either its usual fit on the training split (the validation split picks the best epoch) or
``K`` fold fits (the mean fold accuracy picks it), and then a fresh model trained on train + validation for that
many epochs, which becomes the run's ``best.ckpt``.
"""

from __future__ import annotations

import os
import statistics
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import LearningRateMonitor
from lightning.pytorch.loggers import TensorBoardLogger

from greenhouse_vision.trainers.run_folder import AtomicCheckpointIO

__all__ = ["History", "choose_epoch", "cross_validate", "refit"]


def choose_epoch(curve: list[float], mode: str, count: int) -> int:
    """The 0-based epoch a refit trains to: the latest whose score lies within noise of the best ``b``.

    On a small validation set the accuracy curve saturates early and its maximum is mostly noise: the first
    epoch to touch it (what a best-checkpoint callback keeps) can be a fifth of the schedule, and a refit that
    stops there is undertrained. So for an accuracy-like score (``mode="max"``, in [0, 1]) of ``count``
    photos, "within noise" is two standard errors 2·√(p(1 − p)/count) with p = (b·count + 1)/(count + 2)
    (never zero, also at b = 1), or one photo (1/count) where that is more; for other scores only ties count.
    """
    if not curve:
        raise ValueError("no validation scores to choose an epoch from")
    sign = 1 if mode == "max" else -1
    finite = [e for e, v in enumerate(curve) if v == v]
    if not finite:
        raise ValueError("every validation score is NaN")
    best = max(sign * curve[e] for e in finite)
    tolerance = 0.0
    if mode == "max" and 0 <= best <= 1 and count > 0:
        p = (best * count + 1) / (count + 2)
        tolerance = max(2 * (p * (1 - p) / count) ** 0.5, 1 / count)
    return max(e for e in finite if sign * curve[e] >= best - tolerance - 1e-12)


class History(L.Callback):
    """The logged value of each key in ``keys`` after every validation epoch (sanity checks left out)."""

    def __init__(self, keys: tuple[str, ...]):
        self.keys = keys
        self.values: dict[str, list[float]] = {key: [] for key in keys}

    def on_validation_end(self, trainer, pl_module) -> None:  # after the module's epoch-end logging
        if trainer.sanity_checking:
            return
        for key in self.keys:
            value = trainer.callback_metrics.get(key)
            self.values[key].append(float("nan") if value is None else float(value))


def _trainer(config, root: Path, name: str, callbacks=(), **changes) -> L.Trainer:
    """A Trainer of the run's settings with ``changes``, logging to ``root/name``, saving no checkpoints itself."""
    return L.Trainer(
        **(config.trainer.kwargs() | changes),
        default_root_dir=str(root / name),
        logger=TensorBoardLogger(save_dir=str(root), name=name, version="", default_hp_metric=False),
        callbacks=[LearningRateMonitor(logging_interval="step"), *callbacks],
        enable_checkpointing=False,
        plugins=[AtomicCheckpointIO()],
    )


def cross_validate(config, module, run_dir: Path) -> tuple[dict, dict]:
    """``K`` fold fits of ``max_epochs`` each → the chosen epoch (`choose_epoch` on the mean fold curve, the
    folds' photos pooled) as a ``selected`` dict for `refit`, and a report: each fold's accuracy at that epoch,
    their mean and standard deviation, the mean curve."""
    folds = module.fold_count(config)
    monitor = config.checkpoint.monitor
    curves, thresholds, counts = [], [], []
    for fold in range(folds):
        L.seed_everything(config.seed + fold, workers=True)
        task, datamodule = module.build_fold(config, fold)
        history = History((monitor, "val/threshold"))
        trainer = _trainer(config, run_dir / "folds", f"fold{fold}", num_sanity_val_steps=0, callbacks=[history])
        trainer.fit(task, datamodule=datamodule)
        curves.append(history.values[monitor])
        thresholds.append(history.values["val/threshold"])
        counts.append(datamodule.counts["val"])
    epochs = min(len(curve) for curve in curves)
    mean = [statistics.fmean(curve[e] for curve in curves) for e in range(epochs)]
    pooled = sum(c["negative"] + c["positive"] for c in counts)
    best = choose_epoch(mean, config.checkpoint.mode, pooled)
    at_best = [curve[best] for curve in curves]
    threshold = statistics.fmean(t[best] for t in thresholds)
    smallest = {k: min(c[k] for c in counts) for k in ("negative", "positive")}  # the plan's threshold rule
    report = {
        "folds": folds,
        "monitor": monitor,
        "epoch": best + 1,
        "per_fold": at_best,
        "mean": statistics.fmean(at_best),
        "std": statistics.stdev(at_best) if folds > 1 else 0.0,
        "mean_curve": mean,
    }
    selected = {"epoch": best, "hyper_parameters": {"decision_threshold": threshold}, "val_counts": smallest}
    return selected, report


def refit(config, module, datamodule, selected: dict, run_dir: Path, selected_path: Path | None = None):
    """A task's second fit on train + validation (its ``refit_plan``), or None: a fresh model trains for the
    selected epoch count, its schedule (warm-up, cosine) spanning those epochs; its weights become
    ``checkpoints/best.ckpt`` (the selected checkpoint, if there is one, moves to ``selected.ckpt``).
    Returns ``(trainer, task, datamodule, report)``."""
    plan_for = getattr(module, "refit_plan", None)
    if plan_for is None:
        return None
    L.seed_everything(config.seed, workers=True)
    plan = plan_for(config, datamodule, selected)
    if plan is None:
        return None
    changes = {"max_epochs": plan.epochs, "max_steps": -1, "limit_val_batches": 0, "num_sanity_val_steps": 0}
    trainer = _trainer(config, run_dir, "refit", **changes)
    trainer.fit(plan.task, datamodule=plan.datamodule)
    best = run_dir / "checkpoints" / "best.ckpt"
    if selected_path is not None and trainer.is_global_zero:
        os.replace(selected_path, selected_path.with_name("selected.ckpt"))
        plan.report["selected_checkpoint"] = "checkpoints/selected.ckpt"
    trainer.save_checkpoint(best)  # every tool reads best.ckpt: now the refitted model
    return trainer, plan.task, plan.datamodule, plan.report

"""Config sections every training task shares (trainer, optimiser, checkpointing) and the optimiser factory."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

__all__ = [
    "make_loader",
    "TrainerConfig",
    "OptimConfig",
    "CheckpointConfig",
    "RunConfig",
    "build_optimizer",
    "warmup_cosine",
]


@dataclass
class TrainerConfig:
    """Arguments of `lightning.Trainer`; multi-GPU / multi-node runs change only these (no code change).

    ``devices`` takes what Lightning takes (an int, a list of ids, ``"auto"``); ``strategy`` e.g. ``ddp``;
    ``precision`` e.g. ``32-true``, ``16-mixed``, ``bf16-mixed``.
    """

    accelerator: str = "auto"
    devices: Any = "auto"
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str = "32-true"
    max_epochs: int = 10
    max_steps: int = -1
    limit_train_batches: Any = 1.0
    limit_val_batches: Any = 1.0
    limit_test_batches: Any = 1.0
    val_check_interval: Any = 1.0
    check_val_every_n_epoch: int = 1
    num_sanity_val_steps: int = 2
    log_every_n_steps: int = 20
    gradient_clip_val: float | None = None
    accumulate_grad_batches: int = 1
    deterministic: Any = False
    fast_dev_run: Any = False
    enable_progress_bar: bool = True

    def __post_init__(self):
        bounded = self.max_epochs >= 1 or self.max_steps >= 1 or bool(self.fast_dev_run)
        if not bounded:
            raise ValueError(
                f"trainer.max_epochs={self.max_epochs} with trainer.max_steps={self.max_steps} would train forever; "
                "give max_epochs ≥ 1 or max_steps ≥ 1"
            )
        if self.max_epochs == 0 or self.max_epochs < -1:
            raise ValueError(f"trainer.max_epochs must be ≥ 1 (or -1 with max_steps), got {self.max_epochs}")

    def kwargs(self) -> dict:
        """Keyword arguments for `lightning.Trainer` (whole-epoch limits left out: Lightning's default)."""
        defaults = ("limit_train_batches", "limit_val_batches", "limit_test_batches", "val_check_interval")
        return {k: v for k, v in asdict(self).items() if not (k in defaults and v == 1.0)}


@dataclass
class OptimConfig:
    """Optimiser and learning-rate schedule (stepped every optimiser step, so resuming continues it).

    Attributes:
        name: ``adamw`` or ``sgd`` (with ``momentum`` and Nesterov off).
        schedule: ``cosine`` (linear warm-up, then cosine down to ``min_lr_ratio · lr``) or ``constant``.
        warmup_steps: linear warm-up length in optimiser steps.
    """

    name: str = "adamw"
    lr: float = 1e-3
    weight_decay: float = 1e-4
    momentum: float = 0.9
    schedule: str = "cosine"
    warmup_steps: int = 100
    min_lr_ratio: float = 0.01

    def __post_init__(self):  # at config load: a bad value must not cost a data generation first
        if self.name not in OPTIMIZERS:
            raise ValueError(f"unknown optim.name {self.name!r}; valid optimizers: {list(OPTIMIZERS)}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown optim.schedule {self.schedule!r}; valid schedules: {list(SCHEDULES)}")
        numbers = {"lr": self.lr, "weight_decay": self.weight_decay, "momentum": self.momentum}
        numbers |= {"warmup_steps": self.warmup_steps, "min_lr_ratio": self.min_lr_ratio}
        for key, value in numbers.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"optim.{key} must be a finite number, got {value!r}")
        if self.lr <= 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}")
        if self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError("optim.weight_decay and optim.warmup_steps must be ≥ 0")
        if not 0 <= self.momentum < 1 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("optim.momentum must lie in [0, 1) and optim.min_lr_ratio in [0, 1]")


@dataclass
class CheckpointConfig:
    """Best checkpoint by ``monitor`` (``best.ckpt``) and the latest one (``last.ckpt``)."""

    monitor: str = "val/mrve"
    mode: str = "min"
    save_last: bool = True


@dataclass
class EarlyStoppingConfig:
    """Stop when ``monitor`` (default: the checkpoint's monitored metric) has not improved by ``min_delta`` for
    ``patience`` validations (`lightning.pytorch.callbacks.EarlyStopping`); off unless ``enabled``."""

    enabled: bool = False
    monitor: str | None = None
    patience: int = 3
    min_delta: float = 0.0

    def __post_init__(self):
        if self.patience < 1:
            raise ValueError(f"early_stopping.patience must be ≥ 1, got {self.patience}")


@dataclass
class LoggingConfig:
    """TensorBoard events always; ``csv: true`` adds ``csv/metrics.csv`` (`CSVLogger`) in the run folder too."""

    csv: bool = False


@dataclass
class RunConfig:
    """Top level shared by every task; tasks subclass it and add ``model``, ``data`` and ``loss``."""

    name: str = "run"
    task: str = "volume"
    seed: int = 0
    output_dir: str = "runs"
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    early_stopping: EarlyStoppingConfig = field(default_factory=EarlyStoppingConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)


OPTIMIZERS = ("adamw", "sgd")
SCHEDULES = ("cosine", "constant")


def warmup_cosine(step: int, total_steps: int, warmup_steps: int, min_ratio: float) -> float:
    """The learning-rate factor at ``step``: linear warm-up, then a cosine from 1 to ``min_ratio``."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def build_optimizer(parameters, config: OptimConfig, total_steps: float) -> dict:
    """The ``configure_optimizers`` dict for ``config`` over ``total_steps`` optimiser steps.

    ``total_steps`` is typically ``trainer.estimated_stepping_batches``; when that is unbounded (inf), the
    cosine spans 10 000 steps.
    """
    total_steps = int(total_steps) if math.isfinite(total_steps) else 10_000
    if config.name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {config.name!r}; valid optimizers: {list(OPTIMIZERS)}")
    if config.schedule not in SCHEDULES:
        raise ValueError(f"unknown schedule {config.schedule!r}; valid schedules: {list(SCHEDULES)}")
    if config.name == "adamw":
        optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay)
    else:
        optimizer = torch.optim.SGD(
            parameters, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
        )
    if config.schedule == "constant":
        factor = lambda step: 1.0
    else:
        warmup = min(config.warmup_steps, max(0, total_steps // 5))
        factor = lambda step: warmup_cosine(step, total_steps, warmup, config.min_lr_ratio)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def check_loader_sizes(section: str, batch_size, num_workers) -> None:
    """A config's ``batch_size`` (≥ 1) and ``num_workers`` (≥ 0) as integers, or ValueError naming the key."""
    for key, value, low in (("batch_size", batch_size, 1), ("num_workers", num_workers, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{section}.{key} must be an integer ≥ {low}, got {value!r}")


def make_loader(dataset, batch_size: int, num_workers: int, shuffle: bool) -> torch.utils.data.DataLoader:
    """A DataLoader as every task uses it: shuffled training batches drop the ragged last one."""
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
        drop_last=shuffle and len(dataset) > batch_size,
    )

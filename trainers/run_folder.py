"""Run folders that never mix, lose or misreport a run.

- `RunLock`: one run per folder. The first process of a run (global rank 0) holds ``run.lock``'s exclusive
  ``flock`` (the kernel's: one holder at a time, released when the process dies, so a stale lock is taken over by
  one process only) with its pid, host and start time in it, and removes it when the run ends; a second,
  independent run into a folder holding a live run, a finished run or a stopped one is refused with what is
  there and what to do (``--resume``, or another folder). The other ranks of a DDP run share the folder.
- `AtomicCheckpointIO`: checkpoints are written to a temporary file and renamed into place, so a kill during a
  save never leaves a truncated ``last.ckpt``.
- `resume_checkpoint`: the newest readable checkpoint of a run, naming every unreadable one it skipped.
- `RngState`: the global RNG states (torch, numpy, Python) travel in each checkpoint and are restored on
  resume, so a resumed run draws the same data order, augmentation and dropout as an uninterrupted one.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import random
import socket
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from greenhouse_vision.trainers.checkpoints import read_checkpoint

__all__ = ["AtomicCheckpointIO", "RngState", "RunFolderError", "RunLock", "is_primary_process", "resume_checkpoint"]

log = logging.getLogger(__name__)

LOCK_NAME = "run.lock"


class RunFolderError(ValueError):
    """A run folder cannot take this run (another run is there); the message says what to do."""


def is_primary_process(inherited_run_dir: bool) -> bool:
    """True for the process that owns a run: global rank 0 of torchrun / SLURM and not a child that Lightning's
    launcher started for the other local ranks (those inherit the parent's run folder)."""
    if inherited_run_dir:
        return False
    for name in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if os.environ.get(name, "0") != "0":
            return False
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


class RunLock:
    """Context manager holding ``run_dir/run.lock`` for the duration of a run (see the module docstring).

    Args:
        run_dir: the run folder (created when missing).
        resuming: a ``--resume`` of the run that is there (a stopped run's stale lock is taken over).
        primary: False for the other ranks of a DDP run, which neither check nor take the lock.
    """

    def __init__(self, run_dir: str | Path, resuming: bool, primary: bool = True):
        self.run_dir, self.resuming, self.primary = Path(run_dir), resuming, primary
        self.path = self.run_dir / LOCK_NAME
        self._held = False

    def __enter__(self) -> RunLock:
        if not self.primary:
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        descriptor, previous = self._locked(), ""
        try:
            previous = _read_descriptor(descriptor)
            if previous.strip():  # a lock nobody holds: its run stopped without removing it
                self._take_over_or_refuse(previous)
            os.ftruncate(descriptor, 0)
            os.pwrite(descriptor, json.dumps(record).encode(), 0)
        except BaseException:
            if not previous.strip():  # ours, and refused: leave nothing behind
                self.path.unlink(missing_ok=True)
            os.close(descriptor)
            raise
        self._descriptor, self._held = descriptor, True
        if not self.resuming and (self.run_dir / "config.yaml").exists():
            self.__exit__(None, None, None)
            raise RunFolderError(
                f"{self.run_dir} already holds a run (its config.yaml is there): continue it with "
                f"--resume {self.run_dir}, or give another --run-dir"
            )
        return self

    def _locked(self) -> int:
        """A descriptor of ``run.lock`` holding its exclusive ``flock``: the kernel gives it to one process at a
        time and takes it back when that process dies, however it dies, so two runs can never both take over a
        stale lock. A lock file removed between our open and our lock (its run just finished) is opened again."""
        while True:
            descriptor = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder(_read_descriptor(descriptor))
                os.close(descriptor)
                raise RunFolderError(
                    f"another run is using {self.run_dir} ({_who(holder)}); wait for it to finish or give another "
                    "--run-dir"
                ) from None
            try:
                current = os.stat(self.path).st_ino == os.fstat(descriptor).st_ino
            except FileNotFoundError:
                current = False
            if current:
                return descriptor
            os.close(descriptor)

    def _take_over_or_refuse(self, previous: str) -> None:
        holder = _holder(previous)
        who = _who(holder)
        same_host = holder.get("host") == socket.gethostname()
        try:
            pid = int(holder.get("pid", -1))
        except (TypeError, ValueError):
            pid = -1
        if not same_host or (pid != os.getpid() and _alive(pid)):
            raise RunFolderError(
                f"another run is using {self.run_dir} ({who}); wait for it to finish or give another --run-dir"
                + ("" if same_host else f" (delete {self.path} if that run is gone)")
            )
        if not self.resuming:
            raise RunFolderError(
                f"{self.run_dir} holds a run that stopped without finishing ({who}): continue it with "
                f"--resume {self.run_dir}, or give another --run-dir"
            )
        log.warning("taking over %s from a run that stopped without finishing (%s)", self.run_dir, who)

    def __exit__(self, *exc) -> None:
        if self._held:
            self.path.unlink(missing_ok=True)  # while still holding it: a waiting opener then sees a new file
            os.close(self._descriptor)
            self._held = False


def _read_descriptor(descriptor: int) -> str:
    chunks, offset = [], 0
    while chunk := os.pread(descriptor, 65536, offset):
        chunks.append(chunk)
        offset += len(chunk)
    return b"".join(chunks).decode("utf-8", errors="replace")


def _holder(text: str) -> dict:
    """A lock file's record (empty when it is not one)."""
    try:
        holder = json.loads(text)
    except ValueError:
        return {}
    return holder if isinstance(holder, dict) else {}


def _who(holder: dict) -> str:
    return f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, started {holder.get('started', '?')}"


class AtomicCheckpointIO(TorchCheckpointIO):
    """`TorchCheckpointIO` writing to a temporary file beside the target, then renaming it into place."""

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.partial-{os.getpid()}")
        try:
            super().save_checkpoint(checkpoint, partial, storage_options)
            os.replace(partial, path)
        finally:
            partial.unlink(missing_ok=True)


def resume_checkpoint(run_dir: str | Path) -> Path:
    """``checkpoints/last.ckpt``, or when it is unreadable the newest readable other checkpoint of the run (with a
    warning naming each file skipped); FileNotFoundError when the run has none."""
    folder = Path(run_dir) / "checkpoints"
    last = folder / "last.ckpt"
    others = sorted((p for p in folder.glob("*.ckpt") if p != last), key=lambda p: p.stat().st_mtime, reverse=True)
    candidates = ([last] if last.is_file() else []) + others
    if not candidates:
        raise FileNotFoundError(
            f"--resume {run_dir}: no checkpoints/last.ckpt (or any other checkpoint) to resume from"
        )
    skipped = []
    for path in candidates:
        try:
            read_checkpoint(path)
        except ValueError as error:
            skipped.append(f"{path.name} ({error})")
            continue
        if skipped:
            log.warning("resuming %s from %s: skipped unreadable %s", run_dir, path.name, "; ".join(skipped))
        return path
    raise ValueError(f"--resume {run_dir}: no readable checkpoint ({'; '.join(skipped)})")


class RngState(L.Callback):
    """Carries the global RNG states in every checkpoint and puts them back when a run resumes from one.

    Lightning restores callback states before the fit loop creates the first epoch's data iterator (and runs its
    sanity check with the RNG isolated), so restoring at load time gives the resumed epoch the data order,
    augmentation and dropout draws of the uninterrupted run.
    """

    def state_dict(self) -> dict:
        # plain types and tensors only: checkpoints are read back with torch.load(weights_only=True)
        kind, keys, position, has_gauss, gauss = np.random.get_state()
        return {
            "torch": torch.get_rng_state(),
            "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), int(position), int(has_gauss), float(gauss)],
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }

    def load_state_dict(self, state_dict: dict) -> None:
        torch.set_rng_state(state_dict["torch"])
        kind, keys, position, has_gauss, gauss = state_dict["numpy"]
        np.random.set_state((kind, keys.numpy().astype(np.uint32), position, has_gauss, gauss))
        version, internal, gauss_next = state_dict["python"]
        random.setstate((version, tuple(internal), gauss_next))
        cuda = state_dict["cuda"]
        if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)

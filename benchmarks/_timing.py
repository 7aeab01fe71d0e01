"""Wall-clock timing shared by the benchmark scripts (the harness's own timer, so the figures agree)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for `export`

from greenhouse_vision.bench import time_calls  # noqa: E402


def timings(fn: Callable[[], object], repeats: int, warmup: int = 5) -> list[float]:
    """Seconds per call of ``fn`` over ``repeats`` calls, after ``warmup`` untimed ones."""
    return time_calls(fn, warmup, repeats)

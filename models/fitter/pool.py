"""The hard fitter on a frame's crops in a few worker processes, started once.

The fitter is Python-heavy numpy (thousands of small calls a crop), so threads share one interpreter lock and gain
nothing; processes do. `FitterPool` starts its workers once (``spawn``: the same on every platform; each imports
numpy and the fitter only), and each `fit_many` hands them the frame's crops in interleaved shares. A crop's fit
depends on its points and seed only (`crop_seed`), so the pool returns exactly what `RansacFitter.fit_many`
returns, in the same order.

Example::

    with FitterPool({"fruit": "tomato"}, workers=4) as pool:
        for frame in frames:
            fits = pool.fit_many(frame_crops(frame), seed=0)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from multiprocessing import get_context

import numpy as np

from greenhouse_vision.models.fitter.ransac import RansacFitter
from greenhouse_vision.models.fitter.result import Fit, crop_seed
from greenhouse_vision.models.fitter.settings import FitterSettings

__all__ = ["FitterPool"]

_WORKER_FITTER: RansacFitter | None = None


def _start_worker(settings: dict) -> None:
    global _WORKER_FITTER
    _WORKER_FITTER = RansacFitter(settings)


def _fit_share(share: list[tuple[np.ndarray, int]]) -> list[Fit]:
    return [_WORKER_FITTER.fit(points, seed) for points, seed in share]


class FitterPool:
    """`RansacFitter` in ``workers`` processes (started here, once); `fit_many` as the fitter's own.

    Args:
        settings: `FitterSettings` or a mapping of them (the defaults by default).
        workers: processes (≥ 1).
    """

    def __init__(self, settings: FitterSettings | Mapping | None = None, workers: int = 2):
        if int(workers) < 1:
            raise ValueError(f"workers must be ≥ 1, got {workers}")
        self.fitter = RansacFitter(settings)
        self.workers = int(workers)
        values = asdict(self.fitter.settings)
        self._pool = ProcessPoolExecutor(
            self.workers, mp_context=get_context("spawn"), initializer=_start_worker, initargs=(values,)
        )
        try:  # the workers start now, not inside the first frame
            list(self._pool.map(_fit_share, [[] for _ in range(self.workers)]))
        except BrokenProcessPool as error:
            self._pool.shutdown(wait=False, cancel_futures=True)
            raise RuntimeError(
                "the fitter's worker processes could not start. They are spawned and import your main script: a "
                "script that makes a pool (FitterPool, load(..., workers=N)) at its top level must do so under "
                "`if __name__ == '__main__':`"
            ) from error

    def fit_many(self, crops: Sequence[np.ndarray], seed: int = 0) -> list[Fit]:
        """One fit per crop ``(N_i, 3)``, each seeded by `crop_seed`: what `RansacFitter.fit_many` returns."""
        jobs = [(np.asarray(crop, dtype=np.float64), crop_seed(crop, seed)) for crop in crops]
        shares = [jobs[k :: self.workers] for k in range(self.workers)]  # interleaved: big and small crops mix
        results = list(self._pool.map(_fit_share, shares))
        fits: list[Fit] = [None] * len(jobs)  # type: ignore[list-item]
        for k, share in enumerate(results):
            fits[k :: self.workers] = share
        return fits

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> FitterPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FitterPool({self.fitter!r}, workers={self.workers})"

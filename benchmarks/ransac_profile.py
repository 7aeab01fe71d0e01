"""Where the hard fitter's time goes: per stage, milliseconds per crop and numpy calls per crop.

    python benchmarks/ransac_profile.py [--set realistic] [--points 1000] [--crops 14] [--repeats 3]

The stages are the fitter's own methods (the crop's segmentation, the hypothesis search, the local optimisation
rounds, the geometric refinement, the round-fruit prior, the rest: the window, the refit, the rescaled threshold,
the inliers), timed by wrapping each on the fitter's class (best of ``--repeats`` after a warm-up), and, from one
cProfile run, the number of Python-level calls per crop: at small crops the fitter is bound by the overhead of
each numpy call, not by its arithmetic. Time on an idle machine and say how many threads numpy had
(``OMP_NUM_THREADS``).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.synthetic import generate_crop, named_set  # noqa: E402
from greenhouse_vision.models.fitter import RansacFitter, crop_seed  # noqa: E402
from greenhouse_vision.models.fitter import polish as polish_module  # noqa: E402
from greenhouse_vision.models.fitter import ransac as ransac_module  # noqa: E402

# stage name → (object, attribute) whose calls it is; nested stages are subtracted from their caller's time
STAGES = {
    "segmentation": (ransac_module, "central_components"),
    "search": (RansacFitter, "_search"),
    "local optimisation": (RansacFitter, "_optimize"),
    "geometric refinement": (polish_module, "geometric_refine"),
    "roundness prior": (polish_module, "roundness_shrink"),
}


class StageClock:
    """Wraps each stage's function, adding its wall time (exclusive of the stages it calls) per stage."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self._stack: list[list[float]] = []
        self._saved = []

    def __enter__(self):
        for name, (owner, attribute) in STAGES.items():
            original = getattr(owner, attribute)
            self._saved.append((owner, attribute, original))
            setattr(owner, attribute, self._wrap(name, original))
        return self

    def __exit__(self, *exc):
        for owner, attribute, original in reversed(self._saved):
            setattr(owner, attribute, original)

    def _wrap(self, name, function):
        def timed(*args, **kwargs):
            self._stack.append([0.0])
            began = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent = time.perf_counter() - began
                inner = self._stack.pop()[0]
                self.seconds[name] += spent - inner
                if self._stack:
                    self._stack[-1][0] += spent

        return timed


def _crops(name: str, points: int, count: int) -> list[np.ndarray]:
    out = []
    for i in range(count):
        crop = generate_crop(named_set(name), 5, i)
        rng = np.random.default_rng(i)
        keep = np.sort(rng.choice(len(crop.points), min(points, len(crop.points)), replace=False))
        out.append(replace(crop, points=crop.points[keep]).points)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", default="realistic", help="a synthetic set (default realistic)")
    parser.add_argument("--points", type=int, default=1000, help="points per crop at most")
    parser.add_argument("--crops", type=int, default=14, help="crops (a frame)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    crops = _crops(args.set, args.points, args.crops)
    seeds = [crop_seed(c) for c in crops]
    fitter = RansacFitter()
    run = lambda: [fitter.fit(c, s) for c, s in zip(crops, seeds)]  # noqa: E731
    run()  # warm-up
    best_total, best_stages = float("inf"), None
    for _ in range(args.repeats):
        with StageClock() as clock:
            began = time.perf_counter()
            run()
            total = time.perf_counter() - began
        if total < best_total:
            best_total, best_stages = total, dict(clock.seconds)
    profiler = cProfile.Profile()
    profiler.enable()
    run()
    profiler.disable()
    calls = sum(stat[1] for stat in pstats.Stats(profiler).stats.values())  # primitive calls of every function
    count = len(crops)
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    print(f"{count} {args.set} crops of ≤ {args.points} points, defaults, OMP_NUM_THREADS={threads}")
    print(f"  total {1e3 * best_total / count:.2f} ms/crop, {calls / count:.0f} Python calls/crop")
    rest = best_total - sum(best_stages.values())
    for name in (*STAGES, "rest"):
        seconds = rest if name == "rest" else best_stages.get(name, 0.0)
        print(f"  {name:<22} {1e3 * seconds / count:7.2f} ms/crop  {100 * seconds / best_total:5.1f} %")


if __name__ == "__main__":
    main()

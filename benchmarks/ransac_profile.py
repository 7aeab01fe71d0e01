"""Where the hard fitter's time goes: per stage, milliseconds and the number of torch operators it dispatches.

    python benchmarks/ransac_profile.py [--set realsense_segment] [--points 1000] [--batches 1,14] [--repeats 5]

At small batches the fitter is bound by operator dispatch, not arithmetic: each eager torch call costs a fixed
few microseconds whatever its size, and a fit issues thousands. This prints, for each batch size, the time of each
stage (the crop's segmentation, the hypothesis search, the local optimisation rounds, the geometric refinement, the
round-fruit prior, the rest: refit, rescale, filters, the inliers), best of ``--repeats`` after a warm-up, and,
from one profiled run, how many aten operators each stage dispatches (``top level``: called from Python, the ones
whose overhead is paid one by one; ``all``: with those they call). The host's cost of one trivial operator times
the top-level count is the dispatch floor: the time a fit would take if all its arithmetic were free. Time on an
idle machine (``--threads``, default 2).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("KINETO_LOG_LEVEL", "5")  # the profiler's "no GPU" error line on CPU-only hosts
import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile, record_function  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import greenhouse_vision.models.ransac as ransac_module  # noqa: E402
from greenhouse_vision.datasets.crops import collate_crops  # noqa: E402
from greenhouse_vision.datasets.synthetic import generate_crop, named_set  # noqa: E402
from greenhouse_vision.models.ransac import RansacEllipsoid  # noqa: E402
from greenhouse_vision.trainers.evaluation import crop_seed  # noqa: E402

STAGES = ("segmentation", "search", "local optimisation", "geometric refinement", "roundness prior")


class StageClock:
    """Wraps the fitter's stages so that each call is timed and, under the profiler, labelled with its stage."""

    def __init__(self, fitter: RansacEllipsoid):
        self.seconds: dict[str, float] = defaultdict(float)
        self._original = ransac_module.central_components
        ransac_module.central_components = self._wrap(self._original, "segmentation")
        fitter._search = self._wrap(fitter._search, "search")
        fitter._optimize = self._wrap(fitter._optimize, "local optimisation")
        fitter._geometric = self._wrap(fitter._geometric, "geometric refinement")
        fitter._round = self._wrap(fitter._round, "roundness prior")

    def _wrap(self, function, stage: str):
        def timed(*args, **kwargs):
            began = time.perf_counter()
            with record_function(f"stage::{stage}"):
                out = function(*args, **kwargs)
            self.seconds[stage] += time.perf_counter() - began
            return out

        return timed

    def close(self) -> None:
        ransac_module.central_components = self._original


def trivial_op_seconds(repeats: int = 20000) -> float:
    """The host's cost of one tiny eager operator (an add of two 3-vectors), best of five runs."""
    a, b = torch.ones(3), torch.ones(3)
    best = float("inf")
    for _ in range(5):
        began = time.perf_counter()
        for _ in range(repeats):
            torch.add(a, b)
        best = min(best, (time.perf_counter() - began) / repeats)
    return best


def _stage_of(event) -> str:
    parent = event.cpu_parent
    while parent is not None:
        if parent.name.startswith("stage::"):
            return parent.name[len("stage::") :]
        parent = parent.cpu_parent
    return "rest"


def count_ops(fitter: RansacEllipsoid, points, mask, seeds) -> dict[str, list[int]]:
    """``{stage: [top-level aten ops, all aten ops]}`` of one fit, from the profiler's event tree."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fitter(points, mask, seeds=seeds)
    counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for event in prof.events():
        if not event.name.startswith("aten::"):
            continue
        stage = _stage_of(event)
        parent = event.cpu_parent
        top = parent is None or not parent.name.startswith("aten::")
        counts[stage][0] += int(top)
        counts[stage][1] += 1
    return counts


def profile_batch(fitter, clock: StageClock, crops, repeats: int) -> dict:
    batch = collate_crops(crops)
    points, mask = batch["points"], batch["mask"]
    seeds = torch.tensor([crop_seed(c) for c in crops])
    fitter(points, mask, seeds=seeds)  # warm-up
    best, stages = float("inf"), {}
    for _ in range(repeats):
        clock.seconds.clear()
        began = time.perf_counter()
        fitter(points, mask, seeds=seeds)
        total = time.perf_counter() - began
        if total < best:
            best, stages = total, dict(clock.seconds)
    stages["rest"] = best - sum(stages.values())
    return {"total": best, "stages": stages, "ops": count_ops(fitter, points, mask, seeds)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", default="realsense_segment", help="a named synthetic set")
    parser.add_argument("--points", type=int, default=1000, help="points per crop (a cap for ray-cast sets)")
    parser.add_argument("--batches", default="1,14", help="batch sizes, comma-separated")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",") if b]
    spec = named_set(args.set)
    if spec.generator != "realistic":
        spec = replace(spec, num_points=args.points)
    crops = [generate_crop(spec, 3, i) for i in range(max(batches))]
    median_points = sorted(len(c.points) for c in crops)[len(crops) // 2]
    per_op = trivial_op_seconds()
    print(
        f"{args.set}, median {median_points} points a crop, fitter defaults, {args.threads} threads; "
        f"one trivial torch operator: {per_op * 1e6:.1f} µs on this host"
    )
    print("| batch | stage | ms per batch | share | top-level aten ops | all aten ops | dispatch floor, ms |")
    print("|---|---|---|---|---|---|---|")
    fitter = RansacEllipsoid()
    clock = StageClock(fitter)
    try:
        for size in batches:
            result = profile_batch(fitter, clock, crops[:size], args.repeats)
            total_ops = [0, 0]
            for stage in (*STAGES, "rest"):
                seconds = result["stages"].get(stage, 0.0)
                top, every = result["ops"].get(stage, [0, 0])
                total_ops = [total_ops[0] + top, total_ops[1] + every]
                print(
                    f"| {size} | {stage} | {seconds * 1e3:.2f} | {seconds / result['total']:.0%} | {top} | {every} | "
                    f"{top * per_op * 1e3:.2f} |"
                )
            print(
                f"| {size} | **all** ({result['total'] * 1e3 / size:.2f} ms/cloud) | {result['total'] * 1e3:.2f} | "
                f"100% | {total_ops[0]} | {total_ops[1]} | {total_ops[0] * per_op * 1e3:.2f} |",
                flush=True,
            )
    finally:
        clock.close()


if __name__ == "__main__":
    main()

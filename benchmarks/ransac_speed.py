"""The hard fitter's speed (`models.fitter.RansacFitter`, numpy): ms per crop, one crop and a 14-crop frame.

    python benchmarks/ransac_speed.py [--repeats 3] [--sizes 300,1000,3000] [--options JSON] [--scuf FILE.py:FUNCTION]
        [--json out.json]

1. The thesis's fitter as written (`CLASSIC`, count score at 0.5 mm, 1 000 hypotheses, no adaptive stop) on 14
   noisy-segment crops of 300 points (20 % outliers): the literal loop of the tests (`tests/models/fitter/naive.py`,
   one Python iteration per hypothesis) against the fitter, and their MRVE.
2. The defaults on realistic crops (D435 model) subsampled to each size: ms per crop fitting them one at a time
   and as a 14-crop frame (`fit_many`), and MRVE. With ``--scuf``, the given function (called on each crop's
   ``(N, 3)`` points, metres) is timed on the same crops as a reference; nothing of it is kept here.

Every figure is the best of ``--repeats`` runs after a warm-up, on the threads numpy was given (say which in a
report: ``OMP_NUM_THREADS``); time only on an idle machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.synthetic import THESIS_SETS, generate_crop, named_set  # noqa: E402
from greenhouse_vision.models.fitter import CLASSIC, RansacFitter, crop_seed  # noqa: E402
from greenhouse_vision.models.fitter.ransac import _default_sampler  # noqa: E402

THRESHOLD = 0.0005


def _best(function, repeats: int) -> float:
    function()  # warm-up
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        function()
        times.append(time.perf_counter() - began)
    return min(times)


def _mrve(volumes, crops) -> float:
    errors = [min(abs(v / c.volume - 1), 1.0) if math.isfinite(v) else 1.0 for v, c in zip(volumes, crops)]
    return float(np.mean(errors))


def bench_classic(repeats: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.models.fitter.naive import ransac_naive

    spec = replace(THESIS_SETS["noisy_segment"], num_points=300)
    crops = [generate_crop(spec, 7, i) for i in range(14)]
    fitter = RansacFitter(CLASSIC, threshold=THRESHOLD, confidence=None, local_optimization=False, refit=False)
    fast = _best(lambda: [fitter.fit(c.points, i) for i, c in enumerate(crops)], repeats) / len(crops)
    subsets = [_default_sampler(np.ones(len(c.points), bool), 1000, i) for i, c in enumerate(crops)]
    began = time.perf_counter()
    naive = [ransac_naive(c.points, s, THRESHOLD) for c, s in zip(crops[:2], subsets)]
    slow = (time.perf_counter() - began) / 2
    volumes = [fitter.fit(c.points, i).volume for i, c in enumerate(crops)]
    naive_volumes = [4 / 3 * math.pi * float(np.prod(n["semiaxes"])) if n["found"] else math.nan for n in naive]
    return {
        "naive_ms": 1e3 * slow,
        "fitter_ms": 1e3 * fast,
        "speedup": slow / fast,
        "mrve": _mrve(volumes, crops),
        "naive_mrve_2_crops": _mrve(naive_volumes, crops[:2]),
    }


def _scuf(spec: str):
    path, _, name = spec.rpartition(":")
    if not path or not name:
        raise SystemExit(f"--scuf takes FILE.py:FUNCTION, got {spec!r}")
    module_spec = importlib.util.spec_from_file_location("scuf_reference", path)
    if module_spec is None:
        raise SystemExit(f"--scuf: cannot load {path}")
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return getattr(module, name)


def bench_defaults(repeats: int, sizes, count: int = 14, scuf=None, options: dict | None = None) -> list[dict]:
    rows = []
    source = [generate_crop(named_set("realistic"), 3, i) for i in range(count)]
    fitter = RansacFitter(options)
    for size in sizes:
        crops = []
        for crop in source:
            rng = np.random.default_rng(size)
            keep = rng.choice(len(crop.points), min(size, len(crop.points)), replace=False)
            crops.append(replace(crop, points=crop.points[np.sort(keep)]))
        points = [c.points for c in crops]
        seeds = [crop_seed(p) for p in points]
        one = _best(lambda: [fitter.fit(p, s) for p, s in zip(points, seeds)], repeats) / count
        frame = _best(lambda: fitter.fit_many(points), repeats) / count
        row = {
            "points": size,
            "median_points": int(np.median([len(p) for p in points])),
            "batch1_ms": 1e3 * one,
            "frame_ms_per_crop": 1e3 * frame,
            "mrve": _mrve([f.volume for f in fitter.fit_many(points)], crops),
        }
        if scuf is not None:
            row["scuf_ms"] = 1e3 * _best(lambda: [scuf(p) for p in points], repeats) / count
            row["speedup_batch1"] = row["scuf_ms"] / row["batch1_ms"]
            row["speedup_frame"] = row["scuf_ms"] / row["frame_ms_per_crop"]
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", default="300,1000,3000", help="points per crop, comma-separated")
    parser.add_argument("--scuf", metavar="FILE.py:FUNCTION", help="a reference fitter to time on the same crops")
    parser.add_argument("--only", choices=("classic", "defaults"), help="run one part")
    parser.add_argument("--options", default="{}", help="JSON of FitterSettings values for the defaults part")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    report = {"threads": threads}
    if args.only in (None, "classic"):
        row = report["classic"] = bench_classic(args.repeats)
        print(f"thesis fitter, 1000 hypotheses, N=300 (OMP_NUM_THREADS={threads}):")
        print(f"  naive loop {row['naive_ms']:.0f} ms/crop, fitter {row['fitter_ms']:.1f} ms/crop "
              f"({row['speedup']:.0f}x), MRVE {row['mrve']:.3f}")  # fmt: skip
    if args.only in (None, "defaults"):
        scuf = _scuf(args.scuf) if args.scuf else None
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        options = json.loads(args.options)
        report["defaults"] = bench_defaults(args.repeats, sizes, scuf=scuf, options=options)
        print(f"defaults {args.options} on 14 realistic crops (ms per crop):")
        print(
            f"  {'points':>7} {'batch 1':>8} {'frame':>8} {'MRVE':>6}"
            + (f" {'SCUF':>8} {'x1':>5} {'x14':>5}" if scuf else "")
        )
        for row in report["defaults"]:
            line = f"  {row['points']:>7} {row['batch1_ms']:>8.1f} {row['frame_ms_per_crop']:>8.1f} {row['mrve']:>6.3f}"
            if scuf:
                line += f" {row['scuf_ms']:>8.1f} {row['speedup_batch1']:>5.1f} {row['speedup_frame']:>5.1f}"
            print(line)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

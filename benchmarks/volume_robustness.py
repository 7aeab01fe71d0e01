"""How each volume method's error moves with the share of outliers in a crop.

Sweeps ``outlier_fraction`` of a named synthetic set (default: the thesis's ``noisy_segment``, whose own value
is 0.2) and prints MRVE and mean signed error per method and fraction; ``--plot`` saves MRVE against the
fraction. A regressor that learned a cue of the generator rather than the fruit's shape shows here: it is
accurate at the training mix and drifts away from it (a clean, outlier-free segmentation included).

    .venv/bin/python benchmarks/volume_robustness.py --methods ransac,pointnet2=RUN/checkpoints/best.ckpt \\
        [--set noisy_segment] [--fractions 0,0.05,0.1,0.2,0.3] [--count 200] [--threshold 0.0005] [--plot out.png]
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np

from greenhouse_vision.datasets.synthetic import NAMED_SETS, generate_crop, named_set
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops, summarize


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", required=True, help="e.g. ransac,pointnet2=RUN/checkpoints/best.ckpt")
    parser.add_argument("--set", default="noisy_segment", help=f"base set: {', '.join(sorted(NAMED_SETS))}")
    parser.add_argument("--fractions", default="0,0.05,0.1,0.2,0.3", help="outlier fractions, comma-separated")
    parser.add_argument("--count", type=int, default=200, help="crops per fraction")
    parser.add_argument("--threshold", type=float, default=0.0005, help="RANSAC threshold, metres (the study's)")
    parser.add_argument("--seed", type=int, default=0, help="data seed (0: the test sets' crops)")
    parser.add_argument("--plot", help="save MRVE against the outlier fraction here (PNG)")
    args = parser.parse_args(argv)
    fractions = [float(f) for f in args.fractions.split(",")]
    if any(not 0 <= f < 1 for f in fractions):
        parser.error(f"outlier fractions must lie in [0, 1), got {fractions}")
    methods = build_methods(args.methods, threshold=args.threshold)
    base = named_set(args.set)
    results = {name: [] for name in methods}
    print(f"{args.set}, {args.count} crops per outlier fraction (seed {args.seed}); RANSAC at {args.threshold} m")
    print("| outliers | " + " | ".join(f"{name} MRVE (bias)" for name in methods) + " |")
    print("|---" * (len(methods) + 1) + "|")
    for fraction in fractions:
        spec = replace(base, outlier_fraction=fraction)
        crops = [generate_crop(spec, args.seed, i) for i in range(args.count)]
        rows = evaluate_crops(crops, methods, seed=args.seed, progress=False)
        summary = summarize(rows)
        cells = []
        for name in methods:
            signed = np.array([r["volume_cm3"] / r["true_volume_cm3"] - 1 for r in rows if r["method"] == name])
            signed = signed[np.isfinite(signed)]
            mrve = summary[name]["mrve"] if summary[name]["mrve"] is not None else math.nan
            bias = float(signed.mean()) if len(signed) else math.nan
            results[name].append(mrve)
            cells.append(f"{mrve:.4f} ({bias:+.3f})")
        print(f"| {fraction:.2f} | " + " | ".join(cells) + " |", flush=True)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figure, axis = plt.subplots(figsize=(5, 3.5))
        for name, values in results.items():
            axis.plot(fractions, values, marker="o", label=name)
        axis.axvline(base.outlier_fraction, color="grey", linestyle=":", label=f"{args.set}'s own")
        axis.set(xlabel="outlier fraction", ylabel="MRVE", yscale="log", title=f"{args.set}: error vs outliers")
        axis.legend()
        figure.tight_layout()
        figure.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()

"""How each volume method degrades with each sensor, fruit and clutter artefact — one at a time.

``--sweep artefacts`` (default) starts from the ``realistic`` set's typical settings (the D435 model, deformed fruit,
detector-box clutter) and scales one artefact at a time to 0 (off), 1 (typical) and 2 (twice typical) while the
others stay typical, on the same fruit and poses at every step (crop ``i`` has the same seed). For each method and
step it prints MRVE and the median predicted / true volume (the bias), writes them as JSON and plots MRVE and bias
against the factor, one panel per artefact. ``--sweep outliers`` is the older study: the share of uniform outliers
in a thesis set.

    .venv/bin/python benchmarks/volume_robustness.py --methods ransac,pointnet2=RUN/checkpoints/best.ckpt \\
        [--count 100] [--factors 0,1,2] [--artefacts depth_noise,flying_pixels] [--no-segment] \\
        [--json out.json] [--plot out.png]
    .venv/bin/python benchmarks/volume_robustness.py --sweep outliers --methods ransac [--set noisy_segment] \\
        [--fractions 0,0.05,0.1,0.2,0.3] [--threshold 0.0005]
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from functools import partial

import numpy as np
import torch

from greenhouse_vision.datasets.synthetic import (
    ARTEFACTS,
    D435,
    NAMED_SETS,
    SceneConfig,
    generate_crop,
    named_set,
    render_realistic,
)
from greenhouse_vision.datasets.synthetic.parallel import generate_many
from greenhouse_vision.datasets.synthetic.realistic import D435_DEPTH, SCENE_ARTEFACTS
from greenhouse_vision.datasets.synthetic.sets import rendered_to_crop
from greenhouse_vision.evaluate import add_ransac_arguments, ransac_options
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops, summarize

ALL_ARTEFACTS = (*ARTEFACTS, *SCENE_ARTEFACTS)


def swept_crop(artefact: str, factor: float, seed: int, index: int, fruits=("tomato", "tangerine")):
    """Crop ``index`` of the realistic set with one artefact × ``factor`` (the others typical)."""
    generator = torch.Generator().manual_seed(seed * 1_000_003 + index)
    fruit = fruits[int(torch.randint(len(fruits), (), generator=generator))]
    base = named_set("realistic")
    scene = SceneConfig(fruit=fruit, distance=base.distance, mask=base.mask)
    sensor = D435()
    if artefact in ARTEFACTS:
        sensor = sensor.scaled(**{artefact: factor})
    else:
        scene = scene.scaled(**{artefact: factor})
    rendered = render_realistic(scene, sensor, D435_DEPTH, generator)
    return rendered_to_crop(rendered, f"{artefact}x{factor:g}-{index:06d}")


def _cells(rows, methods) -> dict[str, dict]:
    summary = summarize(rows)
    keys = {"mrve": "mrve", "ratio": "median_ratio", "found": "found_rate"}
    return {name: {short: summary[name][key] for short, key in keys.items()} for name in methods}


def sweep_artefacts(args, methods) -> dict:
    artefacts = args.artefacts.split(",") if args.artefacts else list(ALL_ARTEFACTS)
    unknown = sorted(set(artefacts) - set(ALL_ARTEFACTS))
    if unknown:
        raise SystemExit(f"unknown artefacts {unknown}; valid: {', '.join(ALL_ARTEFACTS)}")
    factors = [float(f) for f in args.factors.split(",")]
    print(f"realistic set, one artefact at a time (others typical); {args.count} crops per step, seed {args.seed}")
    print("cells: MRVE (median predicted/true)")
    print("| artefact | × | " + " | ".join(methods) + " |")
    print("|---|---" + "|---" * len(methods) + "|")
    results = {}
    for artefact in artefacts:
        results[artefact] = {}
        for factor in factors:
            make = partial(swept_crop, artefact, factor, args.seed)
            crops = generate_many(make, args.count, progress=False)
            rows = evaluate_crops(crops, methods, seed=args.seed, progress=False)
            cells = _cells(rows, methods)
            results[artefact][factor] = cells
            text = [f"{c['mrve']:.4f} ({c['ratio']:.3f})" if c["mrve"] is not None else "–" for c in cells.values()]
            print(f"| {artefact} | {factor:g} | " + " | ".join(text) + " |", flush=True)
    return {"sweep": "artefacts", "count": args.count, "seed": args.seed, "factors": factors, "results": results}


def sweep_outliers(args, methods) -> dict:
    fractions = [float(f) for f in args.fractions.split(",")]
    if any(not 0 <= f < 1 for f in fractions):
        raise SystemExit(f"outlier fractions must lie in [0, 1), got {fractions}")
    base = named_set(args.set)
    print(f"{args.set}, {args.count} crops per outlier fraction (seed {args.seed})")
    print("| outliers | " + " | ".join(f"{name} MRVE (median predicted/true)" for name in methods) + " |")
    print("|---" * (len(methods) + 1) + "|")
    results = {"outliers": {}}
    for fraction in fractions:
        spec = replace(base, outlier_fraction=fraction)
        crops = [generate_crop(spec, args.seed, i) for i in range(args.count)]
        cells = _cells(evaluate_crops(crops, methods, seed=args.seed, progress=False), methods)
        results["outliers"][fraction] = cells
        text = [f"{c['mrve']:.4f} ({c['ratio']:.3f})" for c in cells.values()]
        print(f"| {fraction:.2f} | " + " | ".join(text) + " |", flush=True)
    return {"sweep": "outliers", "set": args.set, "count": args.count, "seed": args.seed, "results": results}


def plot(report: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(report["results"])
    columns = min(5, len(panels))
    rows = math.ceil(len(panels) / columns)
    figure, axes = plt.subplots(2 * rows, columns, figsize=(3.2 * columns, 4.4 * rows), squeeze=False)
    for k, artefact in enumerate(panels):
        top, bottom = axes[2 * (k // columns), k % columns], axes[2 * (k // columns) + 1, k % columns]
        steps = report["results"][artefact]
        factors = [float(f) for f in steps]
        for method in next(iter(steps.values())):
            mrve = [steps[f][method]["mrve"] for f in steps]
            ratio = [steps[f][method]["ratio"] for f in steps]
            top.plot(factors, [np.nan if v is None else v for v in mrve], marker="o", label=method)
            bottom.plot(factors, [np.nan if v is None else v for v in ratio], marker="o", label=method)
        top.set(title=artefact, ylabel="MRVE", yscale="log")
        bottom.axhspan(0.95, 1.05, color="grey", alpha=0.15)
        bottom.set(xlabel="× typical" if report["sweep"] == "artefacts" else "outlier fraction", ylabel="pred / true")
    for k in range(len(panels), rows * columns):
        axes[2 * (k // columns), k % columns].axis("off")
        axes[2 * (k // columns) + 1, k % columns].axis("off")
    axes[0, 0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    print(f"plot: {path}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", required=True, help="e.g. ransac,pointnet2=RUN/checkpoints/best.ckpt")
    parser.add_argument("--sweep", choices=("artefacts", "outliers"), default="artefacts")
    parser.add_argument("--artefacts", help=f"comma-separated subset of: {', '.join(ALL_ARTEFACTS)}")
    parser.add_argument("--factors", default="0,1,2", help="artefact strengths (× typical), comma-separated")
    parser.add_argument("--set", default="noisy_segment", help=f"outlier sweep's set: {', '.join(sorted(NAMED_SETS))}")
    parser.add_argument("--fractions", default="0,0.05,0.1,0.2,0.3", help="outlier sweep's fractions")
    parser.add_argument("--count", type=int, default=100, help="crops per step")
    parser.add_argument("--threshold", type=float, help="RANSAC inlier threshold, metres (default: the fitter's)")
    add_ransac_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="data seed (0: the realistic test set's crops)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--plot", help="save the curves here (PNG)")
    args = parser.parse_args(argv)
    methods = build_methods(args.methods, threshold=args.threshold, ransac=ransac_options(args))
    report = sweep_artefacts(args, methods) if args.sweep == "artefacts" else sweep_outliers(args, methods)
    report["methods"] = list(methods)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(report, handle, indent=2)
    if args.plot:
        plot(report, args.plot)


if __name__ == "__main__":
    main()

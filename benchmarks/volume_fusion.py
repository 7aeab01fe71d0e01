"""Single-frame against per-fruit fused volume: each fruit seen in several frames, as a robot driving a row sees it.

Every object is one deformed fruit rendered ``--views`` times by `datasets.synthetic.realistic.render_views`
(turned up to ±40° about the vertical, ±0.15 m in depth, fresh clutter, box and D435 noise per view). Each method
estimates every view; the per-object estimate is the median over its views with a fit (as the yield report and
``gv-predict``'s capture table fuse them). Prints single-frame MRVE, fused MRVE and both biases per method.
With ``--calibration`` (a ``gv-evaluate --calibrate`` file) every calibrated method, and the ensemble where the file
has one, is also fused as the yield report does with error bars: the views weighted by their inverse calibrated
variance; a second table gives that fused MRVE and how often the fused 90 % interval holds the true volume.

    .venv/bin/python benchmarks/volume_fusion.py --methods ransac,pointnet2=RUN/checkpoints/best.ckpt \\
        [--objects 100] [--views 5] [--no-segment] [--calibration cal.json] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from functools import partial

import numpy as np
import torch

from greenhouse_vision.calibration_files import load_calibrations
from greenhouse_vision.datasets.synthetic import SceneConfig, named_set
from greenhouse_vision.datasets.synthetic.parallel import generate_many
from greenhouse_vision.datasets.synthetic.realistic import render_views
from greenhouse_vision.datasets.synthetic.sets import rendered_to_crop
from greenhouse_vision.evaluate import add_ransac_arguments, ransac_options
from greenhouse_vision.trainers.calibration import ENSEMBLE, apply_calibrations, ensemble_rows
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops, summarize
from greenhouse_vision.trainers.yield_report import yield_report


def object_views(views: int, seed: int, index: int, fruits=("tomato", "tangerine")) -> list:
    """The ``views`` crops of object ``index`` (object_id ``obj-INDEX``, frame_id the view)."""
    generator = torch.Generator().manual_seed(seed * 1_000_003 + index)
    fruit = fruits[int(torch.randint(len(fruits), (), generator=generator))]
    base = named_set("realistic")
    scene = SceneConfig(fruit=fruit, distance=base.distance, mask=base.mask)
    crops = []
    for view, rendered in enumerate(render_views(scene, views, generator=generator)):
        crop = rendered_to_crop(rendered, f"obj-{index:05d}")
        crop.frame_id = f"{view:02d}"
        crops.append(crop)
    return crops


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", required=True, help="e.g. ransac,pointnet2=RUN/checkpoints/best.ckpt")
    parser.add_argument("--objects", type=int, default=100)
    parser.add_argument("--views", type=int, default=5)
    add_ransac_arguments(parser)
    parser.add_argument("--threshold", type=float, help="RANSAC inlier threshold, metres")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--calibration", help="a gv-evaluate --calibrate file: also fuse by inverse variance")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args(argv)
    methods = build_methods(args.methods, threshold=args.threshold, ransac=ransac_options(args))
    groups = generate_many(partial(object_views, args.views, args.seed), args.objects, progress=False)
    crops = [crop for group in groups for crop in group]
    rows = evaluate_crops(crops, methods, seed=args.seed, progress=False)  # rows carry object_id and frame_id
    names = list(methods)
    if args.calibration:
        calibrations, _ = load_calibrations(args.calibration)
        apply_calibrations(rows, calibrations)
        if ENSEMBLE in calibrations:
            rows += ensemble_rows(rows, calibrations)
            names.append(ENSEMBLE)
    single = summarize(rows)
    fused = yield_report(rows)
    print(f"{args.objects} objects × {args.views} views (realistic scenes, seed {args.seed})")
    print("| method | single-frame MRVE | single median pred/true | fused MRVE (median of views) | fused pred/true |")
    print("|---|---|---|---|---|")
    report = {"objects": args.objects, "views": args.views, "seed": args.seed, "methods": {}}
    for name in names:
        objects = fused[name]["objects"].values()
        errors = [o["relative_error"] for o in objects if np.isfinite(o["relative_error"])]
        missing = sum(1 for o in objects if not np.isfinite(o["median_cm3"]))
        ratios = [o["median_cm3"] / o["true_cm3"] for o in objects if np.isfinite(o["median_cm3"])]
        # an object no view could fit counts as a total miss (error 1), as a failed single frame does
        fused_mrve = float(np.mean(errors + [1.0] * missing))
        report["methods"][name] = {
            "single_mrve": single[name]["mrve"],
            "single_ratio": single[name]["median_ratio"],
            "fused_mrve": fused_mrve,
            "fused_ratio": float(np.median(ratios)) if ratios else None,
            "objects_without_fit": missing,
        }
        r = report["methods"][name]
        print(
            f"| {name} | {r['single_mrve']:.4f} | {r['single_ratio']:.3f} | {fused_mrve:.4f} | {r['fused_ratio']:.3f} |"
        )
    weighted = [n for n in names if any("fused_cm3" in o for o in fused[n]["objects"].values())]
    if weighted:
        print("\n| method | fused MRVE (inverse variance) | fused 90 % coverage | fused median half-width |")
        print("|---|---|---|---|")
    for name in weighted:
        objects = [o for o in fused[name]["objects"].values() if "fused_cm3" in o]
        errors = [o["fused_error"] if np.isfinite(o["fused_error"]) else 1.0 for o in objects]
        bounded = [o for o in objects if np.isfinite(o["fused_cm3"])]
        inside = [o["fused_lower_cm3"] <= o["true_cm3"] <= o["fused_upper_cm3"] for o in bounded]
        half = [(o["fused_upper_cm3"] - o["fused_lower_cm3"]) / (2 * o["fused_cm3"]) for o in bounded]
        entry = {"weighted_mrve": float(np.mean(errors)), "fused_coverage": float(np.mean(inside))}
        entry["fused_half_width"] = float(np.median(half))
        report["methods"][name].update(entry)
        cells = f"{entry['weighted_mrve']:.4f} | {entry['fused_coverage']:.3f} | ±{entry['fused_half_width']:.0%}"
        print(f"| {name} | {cells} |")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(report, handle, indent=2)


if __name__ == "__main__":
    main()

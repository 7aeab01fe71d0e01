"""The hard fitter's options against each other on the named synthetic sets, several seeds, and crop folders.

    python benchmarks/fitter_options.py [--options '{}' --options '{"relaxed_axis_ratio": null}' ...]
        [--sets realsense_clutter,realistic] [--seeds 0,1,2] [--count 500] [--crops DIR ...] [--fit-seeds 0,1,2]
        [--sensor '{"grazing_law": "nguyen"}']

Each ``--options`` is a JSON object of `RansacEllipsoid` keyword arguments (``{}``: the defaults). Every option set
fits the same crops with the same per-crop seeds as ``gv-evaluate`` (so the defaults' row of a set and seed is
``gv-evaluate --synthetic SET --data-seed SEED --count N --methods ransac``), in batches of 25 (a crop's fit does
not depend on its batch). Printed per set and seed: MRVE (a crop without a fit counts as 1), the median
predicted/true of the found crops, the found rate and the crops above 3× their true volume. ``--fit-seeds`` fits
the same crops again with other random samples (``gv-evaluate --seed``): a small set (a folder of 70 crops of 14
fruit) is compared over several, with a mean row per option. ``--sensor`` (JSON of the fields of the set's own
camera model: `D435`'s, or `ToF`'s for the time-of-flight sets) renders the realistic sets' scenes under another
one. Accuracy only: no timing, so it may run beside other work.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.crops import collate_crops, load_crops  # noqa: E402
from greenhouse_vision.datasets.synthetic import generate_crop, named_set  # noqa: E402
from greenhouse_vision.datasets.synthetic.sets import check_sensor_fields  # noqa: E402
from greenhouse_vision.models.ransac import RansacEllipsoid  # noqa: E402
from greenhouse_vision.trainers.evaluation import crop_seed  # noqa: E402

BATCH = 25


def score(fitter: RansacEllipsoid, crops, fit_seed: int = 0) -> dict:
    """MRVE, median ratio, found rate and crops above 3× of ``fitter`` on ``crops`` (each with its true volume)."""
    true = np.array([c.volume for c in crops], dtype=np.float64)
    volumes, found = [], []
    for start in range(0, len(crops), BATCH):
        chunk = crops[start : start + BATCH]
        batch = collate_crops(chunk)
        fit = fitter(batch["points"], batch["mask"], seeds=torch.tensor([crop_seed(c, fit_seed) for c in chunk]))
        volumes.append(fit.volume.double().numpy())
        found.append(fit.found.numpy())
    volume, hit = np.concatenate(volumes), np.concatenate(found)
    rve = np.where(hit, np.abs(volume - true) / true, 1.0)
    ratio = volume[hit] / true[hit]
    return {
        "mrve": float(rve.mean()),
        "median_ratio": float(np.median(ratio)) if len(ratio) else float("nan"),
        "found": float(hit.mean()),
        "above_3x": int((ratio > 3).sum()),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--options", action="append", help="JSON keyword arguments of RansacEllipsoid (repeat)")
    parser.add_argument(
        "--sets", default="realsense_clutter,realistic,realistic_masked", help="named sets, comma-separated"
    )
    parser.add_argument("--seeds", default="0", help="data seeds, comma-separated")
    parser.add_argument("--count", type=int, default=500, help="crops per set and seed")
    parser.add_argument("--crops", action="append", default=[], help="a folder of labelled crops (repeat)")
    parser.add_argument("--fit-seeds", default="0", help="the fitter's seeds (gv-evaluate --seed), comma-separated")
    parser.add_argument(
        "--sensor",
        help="JSON of camera-model fields for the realistic sets (D435's, or ToF's for the time-of-flight sets), "
        'e.g. \'{"grazing_law": "nguyen"}\'',
    )
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        sensor = json.loads(args.sensor) if args.sensor else None  # fields of each realistic set's own model
        for name in args.sets.split(",") if sensor is not None else []:
            check_sensor_fields(named_set(name), sensor)
    except (TypeError, ValueError) as error:
        parser.error(f"--sensor: {error}")
    torch.set_num_threads(args.threads)
    options = [json.loads(text) for text in (args.options or ["{}"])]
    for option in options:
        if not isinstance(option, dict):
            parser.error(f"--options must be JSON objects, got {option!r}")
    fitters = [RansacEllipsoid(**option) for option in options]  # bad keywords fail before any fitting
    cases = []
    for folder in args.crops:
        crops, _ = load_crops(folder)
        labelled = [c for c in crops if c.volume is not None and c.volume > 0]
        if not labelled:
            parser.error(f"{folder} has no crops with a true volume")
        cases.append((folder, "–", labelled))
    for name in [s for s in args.sets.split(",") if s]:
        for seed in [int(s) for s in args.seeds.split(",") if s]:
            spec = named_set(name)
            use = sensor if spec.generator == "realistic" else None
            cases.append((name, str(seed), [generate_crop(spec, seed, i, sensor=use) for i in range(args.count)]))
    fit_seeds = [int(s) for s in args.fit_seeds.split(",") if s]
    print("| crops | seed | fit seed | options | MRVE | median predicted/true | found | crops > 3× |")
    print("|---|---|---|---|---|---|---|---|")
    for name, seed, crops in cases:
        for option, fitter in zip(options, fitters):
            rows = []
            for fit_seed in fit_seeds:
                rows.append(score(fitter, crops, fit_seed))
                print(_line(name, len(crops), seed, str(fit_seed), option, rows[-1]), flush=True)
            if len(rows) > 1:
                mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
                print(_line(name, len(crops), seed, "mean", option, mean), flush=True)


def _line(name, count, seed, fit_seed, option, row) -> str:
    return (
        f"| {name} ({count}) | {seed} | {fit_seed} | `{json.dumps(option)}` | {row['mrve']:.4f} | "
        f"{row['median_ratio']:.3f} | {row['found']:.3f} | {row['above_3x']:g} |"
    )


if __name__ == "__main__":
    main()

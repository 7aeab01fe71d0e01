"""The hard fitter on time-of-flight views of one fruit before a near background: mixed pixels at its edge.

    python benchmarks/tof_edges.py [--count 24] [--sigma 1.5,4,8,12] [--back 0.25,0.06] [--generous 2]
        [--options '{}' --options '{"edges": 2.0}' ...]

Each crop is `datasets.synthetic.tof.tof_view`: one ellipsoid (semi-axes 26–45 mm, random orientation) at 0.9–1.9 m
seen by a time-of-flight camera whose edge pixels mix the fruit's return and the background's (``--back`` metres
behind the fruit's centre), through a mask grown by ``--generous`` pixels (2: a hand-drawn mask; 0: a tight one),
with range noise σ (``--sigma``, mm at 1 m, growing linearly with depth: sunlight's shot noise). Printed per σ,
background and mask: median predicted / true, MRVE (a crop without a fit counts as 1) and the found rate, for each
``--options`` (JSON of `FitterSettings` values; ``{}``: the defaults). This is a model of the sensor, not a
measured camera: it is a robustness curve, not a figure for one.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.synthetic.tof import tof_view  # noqa: E402
from greenhouse_vision.models.fitter import FitterSettings, RansacFitter  # noqa: E402


def tof_set(count: int, seed: int, sigma: float, back: float, generous: int = 2):
    rng = np.random.default_rng(seed)
    crops = []
    for _ in range(count):
        semiaxes = np.sort(rng.uniform(0.03, 0.045) * rng.uniform(0.85, 1.0, 3))[::-1]
        view = tof_view(rng, semiaxes, rng.uniform(0.9, 1.9), sigma=sigma, back=back, generous=generous)
        crops.append((view.points, view.volume, view.pixels))
    return crops


def score(settings: dict, crops) -> tuple[float, float, float]:
    fitter = RansacFitter(settings)
    fits = [fitter.fit(points, seed, pixels) for seed, (points, _, pixels) in enumerate(crops)]
    ratio = np.array([f.volume / v if f.found else np.nan for f, (_, v, _) in zip(fits, crops)])
    error = np.where(np.isfinite(ratio), np.minimum(np.abs(ratio - 1), 1), 1)
    return float(np.nanmedian(ratio)), float(error.mean()), float(np.isfinite(ratio).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=24)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--sigma", default="1.5,4,8,12", help="depth noise at 1 m, mm, comma-separated")
    parser.add_argument("--back", default="0.25,0.06", help="background behind the fruit, metres, comma-separated")
    parser.add_argument("--generous", default="2", help="pixels the mask is grown by, comma-separated")
    parser.add_argument("--options", action="append", help="JSON of FitterSettings values (repeat; {}: defaults)")
    args = parser.parse_args()
    options = [json.loads(text) for text in (args.options or ["{}", '{"edges": 2.0}'])]
    for option in options:
        FitterSettings.from_dict(option)  # a bad key fails before any fitting
    print("| σ at 1 m | background | mask | " + " | ".join(f"`{json.dumps(o)}`" for o in options) + " |")
    print("|---|---|---|" + "---|" * len(options))
    for sigma in (float(s) / 1000 for s in args.sigma.split(",")):
        for back in (float(b) for b in args.back.split(",")):
            for generous in (int(g) for g in args.generous.split(",")):
                crops = tof_set(args.count, args.seed, sigma, back, generous)
                cells = [score(option, crops) for option in options]
                text = " | ".join(f"{median:.2f} · {mrve:.3f} · {found:.2f}" for median, mrve, found in cells)
                print(f"| {sigma * 1000:.1f} mm | {back * 100:.0f} cm | +{generous} px | {text} |", flush=True)


if __name__ == "__main__":
    main()

"""Reference balls as a time-of-flight camera sees them: the depth scale `fit_sphere` reads against the true one.

    python benchmarks/reference_balls.py [--count 10] [--diameters 60,120] [--sigma 1.5,4,8] [--back 0.06,0.25]
        [--scales 1.0,1.03]

Each view is `datasets.synthetic.tof.tof_view` of a sphere of the given diameter at 0.9–1.9 m: mixed pixels at its
rim against a background ``--back`` metres behind, a mask 2 px generous, range noise σ (mm at 1 m, growing with
depth); every point is then × the true depth scale (a camera whose range reads long). Printed per cell: the median
fitted / known diameter, its interquartile range and the found rate, beside the true scale. A model of the sensor,
not a measured camera.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.synthetic.tof import tof_view  # noqa: E402
from greenhouse_vision.models.fitter.sphere import fit_sphere  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--diameters", default="60,120", help="mm, comma-separated")
    parser.add_argument("--sigma", default="1.5,4,8", help="range noise at 1 m, mm, comma-separated")
    parser.add_argument("--back", default="0.06,0.25", help="background behind the ball's centre, metres")
    parser.add_argument("--scales", default="1.0,1.03", help="true depth scales, comma-separated")
    args = parser.parse_args()
    values = lambda text: [float(v) for v in text.split(",")]  # noqa: E731
    print("| ball | σ at 1 m | background | true scale | fitted / known: median [IQR] | found |")
    print("|---|---|---|---|---|---|")
    for diameter in (d / 1000 for d in values(args.diameters)):
        for sigma in (s / 1000 for s in values(args.sigma)):
            for back in values(args.back):
                for scale in values(args.scales):
                    rng = np.random.default_rng(args.seed)
                    ratios = []
                    for k in range(args.count):
                        view = tof_view(rng, np.full(3, diameter / 2), rng.uniform(0.9, 1.9), sigma=sigma, back=back)
                        fit = fit_sphere(view.points * scale, diameter=diameter, seed=k)
                        ratios.append(fit.scale if fit.found else np.nan)
                    ratios = np.array(ratios)
                    q1, q2, q3 = np.nanpercentile(ratios, [25, 50, 75]) if np.isfinite(ratios).any() else [np.nan] * 3
                    print(
                        f"| {diameter * 1000:.0f} mm | {sigma * 1000:.1f} mm | {back * 100:.0f} cm | {scale:.3f} | "
                        f"{q2:.3f} [{q1:.3f}–{q3:.3f}] | {np.isfinite(ratios).mean():.2f} |",
                        flush=True,
                    )


if __name__ == "__main__":
    main()

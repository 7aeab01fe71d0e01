"""How close the background behind a fruit must be for a time-of-flight camera's mixed pixels to inflate a fit.

The scenes of `realistic_tof` (or `realistic_tof_box`) with a board or canopy always behind the fruit, at a fixed
gap behind its bounding sphere, through the time-of-flight model (`datasets.synthetic.tof_sensor`, the set's own
drawn sunlight and registration): at every gap, the same fruit, poses and clutter. Each ``--options`` (JSON of
fitter settings; ``{}`` the defaults) fits every crop with its own seed. Printed per gap: MRVE · median
predicted/true · found, per option set. Accuracy only (no timing): it may run beside other work.

    .venv/bin/python benchmarks/tof_background.py [--gaps 0,0.01,0.03,0.1,0.3] [--count 60] \\
        [--options '{}' --options '{"edges": 2.0}'] [--set realistic_tof]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.synthetic.sets import generate_crop, named_set  # noqa: E402
from greenhouse_vision.models.fitter import FitterSettings, RansacFitter, crop_seed  # noqa: E402


def crops_at(gap: float, name: str, count: int, seed: int = 0) -> list[tuple[np.ndarray, float]]:
    """``(points, true volume)`` of ``count`` scenes of set ``name`` with the background ``gap`` m behind."""
    spec = named_set(name)
    scene = {"background": 1.0, "background_gap": (gap, gap)}
    crops = [generate_crop(spec, seed, index, scene=scene) for index in range(count)]
    return [(crop.points, crop.volume) for crop in crops]


def score(settings: FitterSettings, crops) -> tuple[float, float, float]:
    fitter = RansacFitter(settings)
    ratios = []
    for points, volume in crops:
        fit = fitter.fit(points, crop_seed(points, 0))
        ratios.append(fit.volume / volume if fit.found else np.nan)
    ratios = np.array(ratios)
    errors = np.where(np.isfinite(ratios), np.minimum(np.abs(ratios - 1), 1.0), 1.0)
    return float(errors.mean()), float(np.nanmedian(ratios)), float(np.isfinite(ratios).mean())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gaps", default="0,0.01,0.03,0.1,0.3", help="metres behind the fruit's bounding sphere")
    parser.add_argument("--count", type=int, default=60)
    parser.add_argument("--set", default="realistic_tof", choices=("realistic_tof", "realistic_tof_box"))
    parser.add_argument("--options", action="append", help="JSON of fitter settings (repeat); default: {}")
    args = parser.parse_args(argv)
    options = args.options or ["{}"]
    settings = [FitterSettings.from_dict(json.loads(o)) for o in options]
    gaps = [float(g) for g in args.gaps.split(",") if g.strip()]
    print(f"| gap behind the fruit (m) | {' | '.join(f'`{o}`' for o in options)} |")
    print("|---|" + "---|" * len(options))
    for gap in gaps:
        crops = crops_at(gap, args.set, args.count)
        cells = [score(s, crops) for s in settings]
        print(f"| {gap:g} | " + " | ".join(f"{m:.3f} · {r:.2f} · {f:.2f}" for m, r, f in cells) + " |", flush=True)
    print("\ncells: MRVE (a crop without a fit counts as 1) · median predicted/true · found")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The hard fitter's bias on ideal ellipsoids under each structure of depth noise, axis by axis.

    python benchmarks/fitter_noise_bias.py [--noise ray,normal] [--sigma 0,0.0015,0.0036] [--grazing 0,1]
        [--distance 1.0] [--count 40] [--options '{}' --options '{"threshold": 0.002}' ...]

Each crop is one axis-aligned ellipsoid (semi-axes of the ``--fruit`` preset, in a random order) at ``--distance``
metres on the optical axis, seen through the D435's 848×480 depth stream (87° field of view): every pixel whose ray
meets it, nothing else — no clutter, no rim loss, no outliers. Its points get one of two noises:

- ``ray``: a stereo camera's: the depth of each pixel is off by N(0, σ_r), σ_r = σ · z² (``--sigma`` is σ at 1 m)
  times ``1 + grazing · (1/cos θ − 1)`` (capped at 8, as `datasets.synthetic.sensor.D435`), so the point moves along
  its ray; at the silhouette the ray is tangent to the skin and the error runs along it;
- ``normal``: the same σ · z² in every direction (what most fitting papers assume).

Printed per noise, σ, grazing and fitter option: the median fitted / true semi-axis across the view (x, y) and along
it (z), the median fitted / true volume, the median shift of the centre along the view (mm, + away from the
camera), and MRVE: which part of a fit each noise biases (docs/results.md, "What biases a clean fit"). Accuracy
only: no timing, so it may run beside other work.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.synthetic.fruit import FRUIT_PRESETS, sample_fruit  # noqa: E402
from greenhouse_vision.datasets.synthetic.raycast import Camera  # noqa: E402
from greenhouse_vision.models.ransac import RansacEllipsoid  # noqa: E402

CAMERA = Camera(width=848, height=480)
GRAZING_CAP = 8.0  # as the D435 model's


def render(semiaxes: np.ndarray, distance: float, noise: str, sigma: float, grazing: float, rng) -> np.ndarray:
    """The points of one axis-aligned ellipsoid centred ``distance`` m down the optical axis, with ``noise``."""
    center = np.array([0.0, 0.0, distance])
    half = int(math.ceil(semiaxes.max() / distance * CAMERA.fx)) + 2
    u = np.arange(-half, half + 1) / CAMERA.fx
    uu, vv = np.meshgrid(u, u)
    rays = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], 1)  # z = 1: the ray parameter is the depth
    inverse = 1 / semiaxes**2
    a = (rays**2 * inverse).sum(1)
    b = -2 * (rays * center * inverse).sum(1)
    c = (center**2 * inverse).sum() - 1
    disc = b * b - 4 * a * c
    hit = disc > 0
    depth = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    rays = rays[hit]
    points = rays * depth[:, None]
    sigma_z = sigma * depth**2
    if noise == "ray":
        normal = (points - center) * inverse
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        cos = np.clip(np.abs((normal * rays).sum(1)) / np.linalg.norm(rays, axis=1), 0.05, 1.0)
        factor = np.minimum(1 + grazing * (1 / cos - 1), GRAZING_CAP)
        return rays * (depth + rng.standard_normal(depth.shape) * sigma_z * factor)[:, None]
    return points + rng.standard_normal(points.shape) * sigma_z[:, None]


def measure(fitter: RansacEllipsoid, crops, distance: float) -> dict:
    axes, volumes, shifts = [], [], []
    for index, (points, semiaxes) in enumerate(crops):
        fit = fitter(torch.as_tensor(points)[None], seeds=torch.tensor([index]))
        if not bool(fit.found[0]):
            volumes.append(np.nan)
            continue
        rotation, fitted = fit.rotation[0].double().numpy(), fit.semiaxes[0].double().numpy()
        along = [fitted[np.argmax(np.abs(rotation[k]))] for k in range(3)]  # the fitted axis nearest x, y, z
        axes.append(np.array(along) / semiaxes)
        volumes.append(float(np.prod(fitted / semiaxes)))
        shifts.append(1000 * (float(fit.center[0, 2]) - distance))
    volumes = np.array(volumes)
    axes = np.array(axes) if axes else np.full((1, 3), np.nan)
    return {
        "lateral": float(np.median(axes[:, :2])),
        "depth": float(np.median(axes[:, 2])),
        "volume": float(np.nanmedian(volumes)),
        "shift": float(np.median(shifts)) if shifts else float("nan"),
        "mrve": float(np.mean(np.where(np.isfinite(volumes), np.abs(volumes - 1), 1.0))),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--noise", default="ray,normal", help="noise structures, comma-separated: ray, normal")
    parser.add_argument("--sigma", default="0,0.0015,0.0036", help="σ at 1 m, metres, comma-separated")
    parser.add_argument("--grazing", default="0,1", help="grazing-angle growth of the ray noise, comma-separated")
    parser.add_argument("--distance", type=float, default=1.0, help="metres to the fruit's centre")
    parser.add_argument("--fruit", default="tangerine", choices=sorted(FRUIT_PRESETS))
    parser.add_argument("--count", type=int, default=40, help="crops per setting")
    parser.add_argument("--options", action="append", help="JSON keyword arguments of RansacEllipsoid (repeat)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    options = [json.loads(text) for text in (args.options or ["{}"])]
    fitters = [RansacEllipsoid(**option) for option in options]  # bad keywords fail before any fitting
    noises = [n for n in args.noise.split(",") if n]
    if set(noises) - {"ray", "normal"}:
        parser.error(f"--noise takes ray and normal, got {args.noise!r}")
    generator = torch.Generator().manual_seed(args.seed)
    order = np.random.default_rng(args.seed)
    shapes = [order.permutation(s) for s in sample_fruit(args.fruit, args.count, generator).semiaxes.numpy()]
    header = "| noise | σ at 1 m | grazing | options | lateral axes | axis along the view | volume | centre shift mm |"
    print(header + " MRVE |")
    print("|---|---|---|---|---|---|---|---|---|")
    for noise in noises:
        for sigma in [float(s) for s in args.sigma.split(",") if s]:
            for grazing in [float(g) for g in args.grazing.split(",") if g] if noise == "ray" else [0.0]:
                rng = np.random.default_rng(args.seed + 1)  # the same fruit and noise draws at every setting
                crops = [(render(s, args.distance, noise, sigma, grazing, rng), s) for s in shapes]
                for option, fitter in zip(options, fitters):
                    row = measure(fitter, crops, args.distance)
                    print(
                        f"| {noise} | {1000 * sigma:g} mm | {grazing:g} | `{json.dumps(option)}` | "
                        f"{row['lateral']:.3f} | {row['depth']:.3f} | {row['volume']:.3f} | {row['shift']:+.2f} | "
                        f"{row['mrve']:.4f} |",
                        flush=True,
                    )


if __name__ == "__main__":
    main()

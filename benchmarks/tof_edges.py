"""The hard fitter on time-of-flight views of one fruit before a near background: mixed pixels at its edge.

    python benchmarks/tof_edges.py [--count 24] [--sigma 1.5,4,8,12] [--back 0.25,0.06]
        [--options '{}' --options '{"free_space": null}' ...]

A time-of-flight pixel returns one depth for its whole footprint: where the footprint straddles the fruit's edge it
mixes the fruit's return and the background's, weighted by their amplitudes (the share of the footprint each
covers over its depth squared, one reflectivity), so its depth lies between the two. Each crop here is one
ellipsoid (semi-axes 26–45 mm, random orientation) at 0.9–1.9 m, each pixel's footprint sampled 4 × 4, a
background plane ``--back`` metres behind the fruit's centre, the instance mask every pixel the fruit touches
grown by 2 pixels (a hand-drawn mask), and Gaussian depth noise of σ (``--sigma``, mm at 1 m, growing linearly
with depth: sunlight's shot noise). Printed per σ and background: median predicted / true, MRVE (a crop without a
fit counts as 1) and the found rate, for each ``--options`` (JSON of `FitterSettings` values; ``{}``: the
defaults). This is a model of the sensor, not a measured camera: it is a robustness curve, not a figure for one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.models.fitter import FitterSettings, RansacFitter  # noqa: E402


def tof_crop(rng, semiaxes, dist, focal=600.0, sigma=0.0015, back=0.25, generous=2, supersample=4):
    """``(points (N, 3), volume)``: one fruit as a time-of-flight camera at the origin sees it through its mask."""
    semiaxes = np.asarray(semiaxes)
    center = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), dist])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    inverse = q @ np.diag(semiaxes**-2) @ q.T
    half = int(semiaxes.max() / dist * focal) + generous + 3
    cu, cv = (int(center[k] / center[2] * focal) for k in (0, 1))
    uu, vv = np.meshgrid(np.arange(cu - half, cu + half + 1), np.arange(cv - half, cv + half + 1))
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    ou, ov = np.meshgrid(offsets, offsets)
    rays = np.stack(
        [(uu.ravel()[:, None] + ou.ravel()) / focal, (vv.ravel()[:, None] + ov.ravel()) / focal,
         np.ones((uu.size, ou.size))], -1)  # fmt: skip
    a = np.einsum("psi,ij,psj->ps", rays, inverse, rays)
    b = -2 * np.einsum("psi,ij,j->ps", rays, inverse, center)
    disc = b * b - 4 * a * (center @ inverse @ center - 1)
    hit = disc > 0
    depth_fruit = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0).sum(1) / np.maximum(hit.sum(1), 1)
    coverage = hit.mean(1)
    far = dist + back
    weight_fruit = coverage / np.where(coverage > 0, depth_fruit, 1.0) ** 2
    weight_back = (1 - coverage) / far**2
    depth = (weight_fruit * depth_fruit + weight_back * far) / (weight_fruit + weight_back)
    mask = (coverage > 0).reshape(uu.shape)
    for _ in range(generous):
        grown = mask.copy()
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        mask = grown
    mask = mask.ravel()
    measured = depth[mask] + rng.normal(0, sigma * depth[mask], mask.sum())
    pixel_rays = np.stack([uu.ravel()[mask] / focal, vv.ravel()[mask] / focal, np.ones(mask.sum())], 1)
    return pixel_rays * measured[:, None], 4 / 3 * math.pi * float(np.prod(semiaxes))


def tof_set(count: int, seed: int, sigma: float, back: float):
    rng = np.random.default_rng(seed)
    crops = []
    for _ in range(count):
        semiaxes = np.sort(rng.uniform(0.03, 0.045) * rng.uniform(0.85, 1.0, 3))[::-1]
        crops.append(tof_crop(rng, semiaxes, rng.uniform(0.9, 1.9), sigma=sigma, back=back))
    return crops


def score(settings: dict, crops) -> tuple[float, float, float]:
    fitter = RansacFitter(settings)
    fits = [fitter.fit(points, seed) for seed, (points, _) in enumerate(crops)]
    ratio = np.array([f.volume / v if f.found else np.nan for f, (_, v) in zip(fits, crops)])
    error = np.where(np.isfinite(ratio), np.minimum(np.abs(ratio - 1), 1), 1)
    return float(np.nanmedian(ratio)), float(error.mean()), float(np.isfinite(ratio).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=24)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--sigma", default="1.5,4,8,12", help="depth noise at 1 m, mm, comma-separated")
    parser.add_argument("--back", default="0.25,0.06", help="background behind the fruit, metres, comma-separated")
    parser.add_argument("--options", action="append", help="JSON of FitterSettings values (repeat; {}: defaults)")
    args = parser.parse_args()
    options = [json.loads(text) for text in (args.options or ["{}", '{"free_space": null}'])]
    for option in options:
        FitterSettings.from_dict(option)  # a bad key fails before any fitting
    print("| σ at 1 m | background | " + " | ".join(f"`{json.dumps(o)}`" for o in options) + " |")
    print("|---|---|" + "---|" * len(options))
    for sigma in (float(s) / 1000 for s in args.sigma.split(",")):
        for back in (float(b) for b in args.back.split(",")):
            crops = tof_set(args.count, args.seed, sigma, back)
            cells = [score(option, crops) for option in options]
            text = " | ".join(f"{median:.2f} · {mrve:.3f} · {found:.2f}" for median, mrve, found in cells)
            print(f"| {sigma * 1000:.1f} mm | {back * 100:.0f} cm | {text} |")


if __name__ == "__main__":
    main()

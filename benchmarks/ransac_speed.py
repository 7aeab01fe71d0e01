"""RANSAC speed: the batched fitter vs the thesis-style naive loop vs the bare scoring product (the floor).

    python benchmarks/ransac_speed.py [--repeats 3] [--naive-clouds 2] [--json out.json]

3D: H ∈ {1 000, 10 000}, N = 300, batches of 1 and 14 noisy-segment crops (20 % outliers). Then crops as they
are used: noisy_segment, realsense_segment and realsense_clutter at N ∈ {300, 1 000, 3 000, 10 000} (a cap for the
ray-cast sets, whose crops hold what the camera sees), batch 1 and 14, default settings (1 000 hypotheses,
adaptive stop) for the thesis's fitter (``CLASSIC``: count score at 2 mm, every point) and the defaults (marginal
score, segmentation, size bounds), and the defaults' numpy twin (`export.ransac_np`, the robot's torch-free
fitter) one crop at a time: ms/cloud (after a warm-up) and MRVE. 2D: our ellipse
RANSAC vs scikit-image's ``ransac(EllipseModel)`` at equal iterations, with IoU. Then peak memory of one
20 000-point cloud with 10 000 hypotheses, measured in a fresh subprocess.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.crops import collate_crops  # noqa: E402
from greenhouse_vision.datasets.synthetic import THESIS_SETS, generate_crop  # noqa: E402
from greenhouse_vision.models.ellipsoid import prepare_points  # noqa: E402
from greenhouse_vision.models.ops import ellipsoid_iou, monomials, sample_subsets  # noqa: E402
from greenhouse_vision.models.ransac import CLASSIC, RansacEllipse, RansacEllipsoid, ransac_naive  # noqa: E402

THRESHOLD = 0.0005


def _best_time(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        function()
        times.append(time.perf_counter() - began)
    return min(times)


def bench_3d(repeats: int, naive_clouds: int) -> list[dict]:
    spec = replace(THESIS_SETS["noisy_segment"], num_points=300)
    crops = [generate_crop(spec, 7, i) for i in range(14)]
    rows = []
    for hypotheses in (1000, 10000):
        fitter = RansacEllipsoid(**CLASSIC, num_hypotheses=hypotheses, threshold=THRESHOLD, confidence=None)
        for batch_size in (1, 14):
            batch = collate_crops(crops[:batch_size])
            points, mask = batch["points"], batch["mask"]
            fast = _best_time(lambda: fitter(points, mask, generator=torch.Generator().manual_seed(0)), repeats)
            design = monomials(prepare_points(points, mask, 3, 9).normalized)  # (B, N, 10)
            coefficients = torch.randn(batch_size, hypotheses, 10)
            floor = _best_time(lambda: coefficients @ design.transpose(1, 2), repeats + 2)  # (B, H, N)
            subsets = sample_subsets(mask, hypotheses, 9, torch.Generator().manual_seed(0)).numpy()
            clouds = min(naive_clouds, batch_size)
            began = time.perf_counter()
            for b in range(clouds):
                ransac_naive(points[b].double().numpy(), subsets[b], THRESHOLD)
            naive = (time.perf_counter() - began) / clouds
            row = {
                "hypotheses": hypotheses,
                "points": 300,
                "batch": batch_size,
                "fitter_ms_per_cloud": 1e3 * fast / batch_size,
                "naive_ms_per_cloud": 1e3 * naive,
                "floor_ms_per_cloud": 1e3 * floor / batch_size,
            }
            row["speedup_vs_naive"] = row["naive_ms_per_cloud"] / row["fitter_ms_per_cloud"]
            row["fitter_over_floor"] = row["fitter_ms_per_cloud"] / row["floor_ms_per_cloud"]
            rows.append(row)
            print(
                f"3D H={hypotheses:>5} N=300 B={batch_size:>2}: fitter {row['fitter_ms_per_cloud']:8.2f} ms/cloud | "
                f"naive {row['naive_ms_per_cloud']:8.1f} ms/cloud ({row['speedup_vs_naive']:6.1f}× slower) | "
                f"scoring product {row['floor_ms_per_cloud']:6.2f} ms/cloud "
                f"(fitter = {row['fitter_over_floor']:.1f}× floor)",
                flush=True,
            )
    return rows


def bench_realistic(repeats: int, sizes=(300, 1000, 3000, 10000), count: int = 14) -> list[dict]:
    from greenhouse_vision.datasets.synthetic import named_set
    from greenhouse_vision.trainers.evaluation import crop_seed

    rows = []
    for name in ("noisy_segment", "realsense_segment", "realsense_clutter"):
        for size in sizes:
            crops = [generate_crop(replace(named_set(name), num_points=size), 3, i) for i in range(count)]
            true = torch.tensor([c.volume for c in crops], dtype=torch.float64)
            points_used = int(np.median([len(c.points) for c in crops]))
            for label, kwargs in (("thesis", CLASSIC), ("defaults", {})):
                fitter = RansacEllipsoid(**kwargs)
                for batch_size in (1, count):
                    batches = [crops[i : i + batch_size] for i in range(0, count, batch_size)][
                        : max(1, 4 // batch_size)
                    ]
                    inputs = []
                    for chunk in batches:
                        batch = collate_crops(chunk)
                        inputs.append((batch["points"], batch["mask"], torch.tensor([crop_seed(c) for c in chunk])))
                    run = lambda: [fitter(p, m, seeds=s) for p, m, s in inputs]
                    run()  # warm-up
                    seconds = _best_time(run, repeats) / sum(len(c) for c in batches)
                    fits = [fitter(p, m, seeds=s) for p, m, s in inputs]
                    volume = torch.cat([f.volume for f in fits])
                    found = torch.cat([f.found for f in fits])
                    truth = true[: len(volume)]
                    rve = torch.where(found, (volume - truth).abs() / truth, torch.ones_like(truth))
                    row = {"set": name, "num_points": points_used, "fitter": label, "batch": batch_size}
                    row |= {"ms_per_cloud": seconds * 1e3, "mrve": float(rve.mean()), "clouds": len(volume)}
                    rows.append(row)
                    _print_row(row)
            rows.append(_numpy_twin_row(name, points_used, crops, true, repeats))
            _print_row(rows[-1])
    return rows


def _print_row(row: dict) -> None:
    print(
        f"{row['set']:18s} N≈{row['num_points']:5d} {row['fitter']:8s} B={row['batch']:2d}: "
        f"{row['ms_per_cloud']:7.2f} ms/cloud, MRVE {row['mrve']:.3f} ({row['clouds']} crops)",
        flush=True,
    )


def _numpy_twin_row(name: str, points_used: int, crops, true: torch.Tensor, repeats: int) -> dict:
    """The defaults' numpy twin (`export.ransac_np`, the robot's torch-free fitter), one crop at a time."""
    from greenhouse_vision.export.ransac_np import RansacNumpy
    from greenhouse_vision.trainers.evaluation import crop_seed

    twin = RansacNumpy()
    chosen = crops[:4]
    inputs = [(c.points.astype(np.float64), crop_seed(c)) for c in chosen]
    run = lambda: [twin.fit(points, seed=seed) for points, seed in inputs]
    run()  # warm-up
    seconds = _best_time(run, repeats) / len(inputs)
    fits = run()
    truth = true[: len(fits)].numpy()
    rve = [abs(f.volume - t) / t if f.found else 1.0 for f, t in zip(fits, truth)]
    row = {"set": name, "num_points": points_used, "fitter": "numpy", "batch": 1}
    return row | {"ms_per_cloud": seconds * 1e3, "mrve": float(np.mean(rve)), "clouds": len(fits)}


def _ellipse_points(count: int, num_points: int, generator: torch.Generator):
    semiaxes = (0.02 + 0.02 * torch.rand(count, 2, generator=generator, dtype=torch.float64)).sort(-1, True).values
    angle = math.pi * torch.rand(count, generator=generator, dtype=torch.float64)
    rotation = torch.stack([angle.cos(), -angle.sin(), angle.sin(), angle.cos()], -1).view(count, 2, 2)
    center = 0.05 * torch.randn(count, 2, generator=generator, dtype=torch.float64)
    inliers = int(0.8 * num_points)
    t = 2 * math.pi * torch.rand(count, inliers, generator=generator, dtype=torch.float64)
    local = torch.stack([t.cos(), t.sin()], -1) * semiaxes[:, None]
    points = center[:, None] + local @ rotation.transpose(1, 2)
    points = points + 2e-4 * torch.randn(points.shape, generator=generator, dtype=torch.float64)
    outliers = center[:, None] + 0.1 * (
        torch.rand(count, num_points - inliers, 2, generator=generator, dtype=torch.float64) - 0.5
    )
    return torch.cat([points, outliers], 1), center, semiaxes, rotation


def bench_2d(iterations: int = 1000, count: int = 14) -> dict:
    from skimage.measure import EllipseModel, ransac

    points, center, semiaxes, rotation = _ellipse_points(count, 300, torch.Generator().manual_seed(3))
    fitter = RansacEllipse(**CLASSIC, num_hypotheses=iterations, threshold=THRESHOLD, confidence=None)
    began = time.perf_counter()
    fit = fitter(points, generator=torch.Generator().manual_seed(0))
    ours = (time.perf_counter() - began) / count
    iou_ours, _ = ellipsoid_iou(fit.center, fit.semiaxes, fit.rotation, center, semiaxes, rotation)
    began = time.perf_counter()
    params = []
    for b in range(count):
        model, _ = ransac(
            points[b].numpy(), EllipseModel, min_samples=5, residual_threshold=THRESHOLD, max_trials=iterations, rng=b
        )
        params.append(model)
    theirs = (time.perf_counter() - began) / count
    sk_center = torch.tensor(np.array([m.center for m in params]))
    sk_axes = torch.tensor(np.array([m.axis_lengths for m in params]))
    theta = torch.tensor([float(m.theta) for m in params], dtype=torch.float64)
    sk_rotation = torch.stack([theta.cos(), -theta.sin(), theta.sin(), theta.cos()], -1).view(count, 2, 2)
    iou_sk, _ = ellipsoid_iou(sk_center, sk_axes, sk_rotation, center, semiaxes, rotation)
    result = {
        "iterations": iterations,
        "ours_ms_per_cloud": 1e3 * ours,
        "skimage_ms_per_cloud": 1e3 * theirs,
        "speedup": theirs / ours,
        "ours_mean_iou": float(torch.nan_to_num(iou_ours).mean()),
        "skimage_mean_iou": float(torch.nan_to_num(iou_sk).mean()),
    }
    print(
        f"2D ellipses, {iterations} iterations, N=300, 20 % outliers: ours {result['ours_ms_per_cloud']:.2f} ms/cloud "
        f"(IoU {result['ours_mean_iou']:.3f}) | scikit-image {result['skimage_ms_per_cloud']:.1f} ms/cloud "
        f"(IoU {result['skimage_mean_iou']:.3f}) | {result['speedup']:.0f}× faster",
        flush=True,
    )
    return result


def _memory_child() -> None:
    generator = torch.Generator().manual_seed(0)
    u = torch.randn(1, 20000, 3, generator=generator)
    points = u / u.norm(dim=-1, keepdim=True) * torch.tensor([0.04, 0.035, 0.03]) + torch.tensor([0.0, 0.0, 1.0])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fit = RansacEllipsoid(**CLASSIC, num_hypotheses=10000, threshold=THRESHOLD, confidence=None)(
        points, generator=generator
    )
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"peak_rss_mb": after / 1024, "baseline_rss_mb": before / 1024, "found": bool(fit.found[0])}))


def bench_memory() -> dict:
    output = subprocess.run([sys.executable, __file__, "--memory-child"], capture_output=True, text=True, check=True)
    result = json.loads(output.stdout.strip().splitlines()[-1])
    print(
        f"memory: 20 000 points × 10 000 hypotheses: peak RSS {result['peak_rss_mb']:.0f} MB "
        f"(process baseline {result['baseline_rss_mb']:.0f} MB), found={result['found']}",
        flush=True,
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--naive-clouds", type=int, default=2, help="clouds timed with the slow naive loop")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--only", choices=("3d", "realistic", "2d", "memory"), help="run one part")
    parser.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_child:
        _memory_child()
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads", flush=True)
    parts = {
        "3d": lambda: bench_3d(args.repeats, args.naive_clouds),
        "realistic": lambda: bench_realistic(args.repeats),
        "2d": bench_2d,
        "memory": bench_memory,
    }
    results = {name: part() for name, part in parts.items() if args.only in (None, name)}
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

"""Differentiable RANSAC speed: forward + backward at B = 32 clouds, H = 1024 hypotheses, N = 512 points.

.venv/bin/python benchmarks/diff_ransac_speed.py [--batch 32] [--hypotheses 1024] [--points 512] [--alpha 1000]

Also times the hybrid model's inference (batch 1 and 14 crops) and a training step (batch 16).

Backward skips hypotheses whose softmax weight is negligible, so a flatter softmax (smaller --alpha) costs more.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from _timing import timings

from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.datasets.volume import resample_indices
from greenhouse_vision.models.hybrid import HybridRansacVolume
from greenhouse_vision.models.soft_ransac import SoftRansacEllipsoid


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--hypotheses", type=int, default=1024)
    parser.add_argument("--points", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--alpha", type=float, default=1000.0, help="softmax sharpness (the layer's default)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    spec = named_set("noisy_segment")
    crops = [generate_crop(spec, 0, i) for i in range(args.batch)]
    generator = torch.Generator().manual_seed(0)
    # every cloud resampled to N points (a random subset, or all plus repeats), as in training
    points = torch.stack(
        [
            torch.as_tensor(c.points, dtype=torch.float32)[resample_indices(len(c.points), args.points, generator)]
            for c in crops
        ]
    )
    model = SoftRansacEllipsoid(num_hypotheses=args.hypotheses, threshold=5e-4, alpha=args.alpha)
    sizes = f"B={args.batch} H={args.hypotheses} N={args.points} alpha={args.alpha:g}"
    print(f"torch {torch.__version__}, {args.threads} threads, float32, {sizes}, noisy_segment crops")
    for sampling in ("uniform", "gumbel"):
        model.sampling = sampling

        def forward_backward():
            cloud = points.clone().requires_grad_()
            logits = torch.zeros(cloud.shape[:2], requires_grad=True)
            fit = model(cloud, generator=torch.Generator().manual_seed(0), logits=logits)
            fit.volume.sum().backward()

        def forward():
            with torch.no_grad():
                model(points, generator=torch.Generator().manual_seed(0), logits=torch.zeros(points.shape[:2]))

        both = statistics.median(timings(forward_backward, args.repeats, warmup=1))
        only = statistics.median(timings(forward, args.repeats, warmup=1))
        print(f"  {sampling:<8} forward {only * 1e3:7.1f} ms, forward + backward {both * 1e3:7.1f} ms")
    hybrid(crops, args.repeats)


def hybrid(crops, repeats: int) -> None:
    """The hybrid model (untrained weights; the cost does not depend on them): inference and a training step."""
    model = HybridRansacVolume()
    generator = torch.Generator().manual_seed(0)
    print(f"hybrid_ransac ({model.fitter.num_hypotheses} hypotheses, {model.fit_dtype}), eager:")
    for batch, count in ((1, 270), (14, 270), (16, 512)):
        points = torch.stack(
            [
                torch.as_tensor(c.points, dtype=torch.float32)[resample_indices(len(c.points), count, generator)]
                for c in crops[:batch]
            ]
        )

        def infer():
            with torch.no_grad():
                model(points, generator=torch.Generator().manual_seed(0))

        model.eval()
        latency = statistics.median(timings(infer, repeats, warmup=1))
        line = f"  B={batch:<3} N={count}: inference {latency * 1e3:7.1f} ms"
        if batch == 16:
            model.train()

            def step():
                model(points, generator=torch.Generator().manual_seed(0))["log_volume"].sum().backward()

            seconds = statistics.median(timings(step, repeats, warmup=1))
            line += f", training step (forward + backward) {seconds * 1e3:.1f} ms"
        print(line)


if __name__ == "__main__":
    main()

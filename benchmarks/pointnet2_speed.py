"""PointNet++ regressor speed in torch eager: batch-1 latency at N = 130 / 270 / 830, batch-64 throughput, and
the training step (forward + backward + AdamW) at the training config's batch size.

Crops are resampled to the network's 512 points as `evaluate.py` and the ONNX runtime feed them
(`greenhouse_vision.preprocess.resample_points`; ``--raw`` feeds the N points as they are), for each number of
test-time rolls in ``--test-rotations``.

    .venv/bin/python benchmarks/pointnet2_speed.py [--preset paper] [--threads 2] [--test-rotations 1 4 8]
"""

from __future__ import annotations

import argparse
import platform
import statistics

import numpy as np
import torch
from _timing import timings

from greenhouse_vision.models.pointnet2 import PointNet2Volume
from greenhouse_vision.preprocess import resample_points


def _cloud(batch: int, count: int, generator: torch.Generator) -> torch.Tensor:
    direction = torch.randn(batch, count, 3, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    direction[..., 2] = -direction[..., 2].abs()
    return 0.03 * direction + torch.tensor([0.0, 0.0, 1.0])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--train-batch", type=int, default=16)
    parser.add_argument("--train-points", type=int, default=512)
    parser.add_argument("--test-rotations", type=int, nargs="+", default=[1], metavar="K")
    parser.add_argument("--raw", action="store_true", help="feed each crop's N points, not resampled to 512")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    generator = torch.Generator().manual_seed(0)
    model = PointNet2Volume(args.preset).eval()
    params = sum(p.numel() for p in model.parameters())
    print(
        f"PointNet++ preset {args.preset} ({params:,} parameters), torch {torch.__version__}, {args.threads} threads, "
        f"{platform.processor() or platform.machine()}"
    )
    print("| case | median | p95 | per cloud |")
    print("|---|---|---|---|")

    def prepare(clouds: torch.Tensor) -> torch.Tensor:
        if args.raw:
            return clouds
        rng = np.random.default_rng(0)
        return torch.from_numpy(np.stack([resample_points(c, model.num_points, rng) for c in clouds.numpy()]))

    with torch.inference_mode():
        for rotations in args.test_rotations:
            model.test_rotations = rotations
            views = f", {rotations} rolls" if rotations > 1 else ""
            for count in (130, 270, 830):
                x = prepare(_cloud(1, count, generator))
                times = timings(lambda: model(x), args.repeats)
                median = statistics.median(times)
                p95 = sorted(times)[int(0.95 * (len(times) - 1))]
                print(
                    f"| batch 1, N = {count}{views} | {median * 1e3:.2f} ms | {p95 * 1e3:.2f} ms | "
                    f"{median * 1e3:.2f} ms |"
                )
            x = prepare(_cloud(64, 270, generator))
            times = timings(lambda: model(x), max(5, args.repeats // 5), warmup=2)
            median = statistics.median(times)
            print(
                f"| batch 64, N = 270{views} | {median * 1e3:.1f} ms | {sorted(times)[-1] * 1e3:.1f} ms (max) | "
                f"{median / 64 * 1e3:.2f} ms ({64 / median:.0f} clouds/s) |"
            )
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = _cloud(args.train_batch, args.train_points, generator)
    target = torch.full((args.train_batch,), 4.6)

    def step():
        optimizer.zero_grad()
        loss = (model(x)["log_volume"] - target).abs().mean()
        loss.backward()
        optimizer.step()

    times = timings(step, max(5, args.repeats // 5), warmup=2)
    median = statistics.median(times)
    print(
        f"| train step, batch {args.train_batch}, N = {args.train_points} | {median * 1e3:.0f} ms | "
        f"{sorted(times)[-1] * 1e3:.0f} ms (max) | {median / args.train_batch * 1e3:.1f} ms |"
    )


if __name__ == "__main__":
    main()

"""Classifier speed in torch eager: inference and training images/s at 256 and 1056 px.

.venv/bin/python benchmarks/classifier_speed.py [--models mobilenetv3_small,yolov8n_cls] [--sizes 256,1056]
"""

from __future__ import annotations

import argparse
import statistics

import torch
from _timing import timings

from greenhouse_vision.models import build_model


def _median_seconds(fn, repeats: int, warmup: int = 2) -> float:
    return statistics.median(timings(fn, repeats, warmup))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", default="mobilenetv3_small,yolov8n_cls")
    parser.add_argument("--sizes", default="256,1056")
    parser.add_argument("--batch", type=int, default=8, help="batch for throughput and training")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, CPU eager, batch {args.batch}")
    print("| model | px | params | latency batch 1 | inference img/s | training img/s |")
    print("|---|---|---|---|---|---|")
    for name in args.models.split(","):
        model = build_model(name, num_classes=2)
        params = sum(p.numel() for p in model.parameters())
        for size in (int(s) for s in args.sizes.split(",")):
            model.eval()
            one = torch.rand(1, 3, size, size)
            batch = torch.rand(args.batch, 3, size, size)
            with torch.inference_mode():
                latency = _median_seconds(lambda: model(one), args.repeats)
                throughput = args.batch / _median_seconds(lambda: model(batch), args.repeats)
            model.train()
            optimizer = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)
            labels = torch.randint(2, (args.batch,))

            def step():
                optimizer.zero_grad()
                torch.nn.functional.cross_entropy(model(batch), labels).backward()
                optimizer.step()

            training = args.batch / _median_seconds(step, max(2, args.repeats // 2), warmup=1)
            print(
                f"| {name} | {size} | {params / 1e6:.2f} M | {latency * 1e3:.1f} ms | {throughput:.1f} | "
                f"{training:.1f} |"
            )


if __name__ == "__main__":
    main()

"""Train a model from a config, test it on the held-out split, write everything to a run folder.

    python train.py --config configs/volume/pointnet2.yaml [--set data.batch_size=16 trainer.max_epochs=5]
    python train.py --config configs/mildew/yolov8n_cls.yaml --set data.variant=duplicate data.source=leaves/
    python train.py --resume runs/volume/pointnet2/20261213-101500      # continue a stopped run
    torchrun --nproc-per-node 4 train.py --config ... --set trainer.devices=4 trainer.strategy=ddp \\
        --run-dir runs/volume/pointnet2/ddp                           # every rank writes to one folder

The run folder holds config.yaml, checkpoints/{best,last}.ckpt, TensorBoard events and metrics.json.
"""

from __future__ import annotations

import argparse
import logging
import sys

from trainers.runner import train


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="a YAML config, e.g. configs/volume/pointnet2.yaml")
    source.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its checkpoints/last.ckpt")
    parser.add_argument(
        "--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", help="config overrides (YAML values)"
    )
    parser.add_argument("--run-dir", help="write the run here instead of a new timestamped folder")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    try:
        metrics = train(args.config, args.set, resume=args.resume, run_dir=args.run_dir)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"best {metrics['monitor']} = {metrics['best_score']} ({metrics['best_checkpoint']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

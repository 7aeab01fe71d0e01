"""Train a model from a config, test it on the held-out split, write everything to a run folder.

    gv-train --config volume/pointnet2 [--set data.batch_size=16 trainer.max_epochs=5]
    gv-train --config mildew/yolov8n_cls --set data.variant=duplicate data.source=leaves/
    gv-train --resume runs/volume/pointnet2/20261213-101500      # continue a stopped run
    torchrun --nproc-per-node 4 train.py --config ... --set trainer.devices=4 trainer.strategy=ddp \\
        --run-dir runs/volume/pointnet2/ddp                      # every rank writes to one folder

``--config`` takes a file or a shipped config's name (``volume/pointnet2``); ``python train.py`` in the
repository is the same command.

The run folder holds config.yaml, checkpoints/{best,last}.ckpt, TensorBoard events and metrics.json.
"""

from __future__ import annotations

import argparse
import logging
import sys


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="gv-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="a YAML config file or a shipped config's name, e.g. volume/pointnet2")
    source.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its checkpoints/last.ckpt")
    parser.add_argument(
        "--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", help="config overrides (YAML values)"
    )
    parser.add_argument("--run-dir", help="write the run here instead of a new timestamped folder")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    from greenhouse_vision.trainers.runner import train  # after parsing: --help stays fast (no Lightning import)

    try:
        metrics = train(args.config, args.set, resume=args.resume, run_dir=args.run_dir)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"best {metrics['monitor']} = {metrics['best_score']} ({metrics['best_checkpoint']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

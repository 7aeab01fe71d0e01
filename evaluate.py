"""Evaluate volume methods on crops, or run a fitter study from a config.

python evaluate.py --data DIR --methods ransac,llsq,direct [--iterations 1000] [--threshold 0.001]
                   [--json out.json] [--csv per_crop.csv]
python evaluate.py --config configs/fit/thesis_tables.yaml [--set data.count=50]
"""

from __future__ import annotations

import argparse
import logging
import sys

from trainers.config import load_config
from trainers.evaluation import build_methods, evaluate_crops, load_crops, markdown_table, summarize, write_outputs
from trainers.fit_study import FitStudyConfig, run_fit_study


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", help="crop directory (.npz / .ply / .pcd, searched recursively)")
    source.add_argument("--config", help="a study config, e.g. configs/fit/thesis_tables.yaml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    parser.add_argument("--methods", default="ransac,llsq,direct", help="comma-separated fitters")
    parser.add_argument("--iterations", type=int, help="RANSAC hypotheses per cloud (default 1000)")
    parser.add_argument("--threshold", type=float, help="RANSAC inlier threshold in metres (default 0.002)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write per-method metrics here")
    parser.add_argument("--csv", help="write one row per crop and method here")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    args = parse_args(argv)
    if args.config:
        run_fit_study(load_config(args.config, FitStudyConfig, args.set), progress=not args.no_progress)
        return 0
    methods = build_methods(args.methods, args.iterations, args.threshold)
    crops, skipped = load_crops(args.data)
    if not crops:
        print(f"no readable crops under {args.data} ({len(skipped)} unreadable)", file=sys.stderr)
        return 1
    rows = evaluate_crops(crops, methods, args.batch_size, args.seed, progress=not args.no_progress)
    summary = summarize(rows)
    print(markdown_table(summary, title=f"{len(crops)} crops from {args.data} ({len(skipped)} unreadable, skipped)"))
    extra = {"data": args.data, "num_crops": len(crops), "skipped_files": skipped}
    write_outputs(rows, summary, args.json, args.csv, extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())

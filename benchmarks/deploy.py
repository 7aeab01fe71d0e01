"""Deployment benchmark: export the default checkpoints (training small ones first when none exist) and every
classifier architecture at 1056 px, then run ``gv-export bench`` on them against the robot-laptop profile.

.venv/bin/python benchmarks/deploy.py [--threads 2] [--out runs/export] [--models mobilenetv3_small,...]

Writes ``OUT/*.onnx``, ``OUT/export.json`` (time, nodes, parity per model) and ``OUT/bench.{json,md}``.
The untrained 1056 px classifiers are for timing only (the budget concerns 1056 px frames); the big ones are
timed with a per-batch time limit so the whole run stays within minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# only torch-free imports at the top: the harness's spawned children re-import this module, and their peak RSS
# must be the model's, not torch's
from greenhouse_vision.bench import bench, format_table, load_profile, write_reports  # noqa: E402

DEFAULTS = {
    "pointnet2": ("configs/volume/pointnet2.yaml", "runs/volume/pointnet2/latest/checkpoints/best.ckpt"),
    "mildew_quick": ("configs/mildew/quick.yaml", "runs/mildew/quick/latest/checkpoints/best.ckpt"),
}
# a few minutes of training when no checkpoint exists: enough for a usable model, not a good one
SMALL = {
    "pointnet2": ["name=pointnet2_small", "data.synthetic.train_count=2000", "trainer.max_epochs=1"],
    "mildew_quick": ["name=quick_small", "trainer.max_epochs=2"],
}
CLASSIFIERS = [
    "mobilenetv3_small",
    "mobilenetv3_large",
    "yolov8n_cls",
    "yolov8s_cls",
    "yolov8m_cls",
    "resnet34",
    "resnet152",
    "efficientnet_b3",
    "efficientnet_b4",
    "efficientnet_v2_l",
]


def _checkpoint(name: str) -> Path:
    config, path = DEFAULTS[name]
    path = ROOT / path
    small = path.parents[3] / SMALL[name][0].split("=")[1] / "latest" / "checkpoints" / "best.ckpt"
    for candidate in (path, small):
        if candidate.is_file():
            return candidate
    print(f"no checkpoint at {path}: training a small {name} first", flush=True)
    command = [sys.executable, "train.py", "--config", config, "--set", *SMALL[name]]
    subprocess.run(command, cwd=ROOT, check=True)
    return small


def _export(exportable, out: Path, source: str) -> dict:
    from greenhouse_vision.export.onnx_export import check_parity, export_onnx, format_report

    result = export_onnx(exportable, out)
    cases = check_parity(exportable, result.path)
    print(format_report(result, cases, exportable.task), flush=True)
    worst = {k: max(c.max_abs_diff[k] for c in cases) for k in cases[0].max_abs_diff}
    return {
        "source": source,
        "onnx": str(out),
        "exporter": result.exporter,
        "seconds": result.seconds,
        "nodes": result.nodes,
        "mib": result.size_bytes / 2**20,
        "worst_abs_diff": worst,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/export")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--models", default=",".join(CLASSIFIERS), help="classifier architectures at 1056 px")
    parser.add_argument("--profile", default="profiles/robot_laptop")
    parser.add_argument("--time-limit", type=float, default=20.0, help="seconds per batch for untrained models")
    args = parser.parse_args(argv)
    from greenhouse_vision.export.onnx_export import from_checkpoint, from_config

    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    exports, trained, checkpoints = [], [], []
    for name in DEFAULTS:
        ckpt = _checkpoint(name)
        exports.append(_export(from_checkpoint(ckpt), out / f"{name}.onnx", str(ckpt)))
        trained.append(out / f"{name}.onnx")
        checkpoints.append(ckpt)
    untrained = []
    for model in filter(None, args.models.split(",")):
        config = ROOT / "configs" / "mildew" / f"{model}.yaml"
        path = out / f"{model}_1056.onnx"
        exports.append(_export(from_config(config, ["data.image_size=1056"]), path, str(config)))
        untrained.append(path)
    (out / "export.json").write_text(json.dumps(exports, indent=2))
    print("\nexport: model, exporter, seconds, nodes, MiB, worst |onnxruntime - torch|")
    for e in exports:
        diffs = ", ".join(f"{k} {v:.1e}" for k, v in e["worst_abs_diff"].items())
        name = Path(e["onnx"]).stem
        print(f"  {name:<26} {e['exporter']:<8} {e['seconds']:6.1f} {e['nodes']:6d} {e['mib']:7.1f}  {diffs}")

    profile = load_profile(args.profile)
    report = bench(trained, profile, ckpts=checkpoints, threads=args.threads)
    # mobilenetv3_small at 1056 px is the budget's reference model: full 100 runs; the rest within a time limit
    first, rest = untrained[:1], untrained[1:]
    if first:
        report["models"] += bench(first, profile, threads=args.threads)["models"]
    if rest:
        report["models"] += bench(rest, profile, threads=args.threads, time_limit=args.time_limit)["models"]
    print(format_table(report))
    write_reports(report, out / "bench.json", out / "bench.md")
    print(f"\nwrote {out / 'bench.md'} and {out / 'bench.json'}")


if __name__ == "__main__":
    main()

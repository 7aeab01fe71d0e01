"""Few-shot calibration on synthetic domain shifts: a calibration made on the `realistic` set, updated with 20 fruit
(several views each) of a shifted domain, tested on 200 other fruit of that domain.

    python benchmarks/few_shot.py --methods ransac,pointnet2=RUN/checkpoints/best.ckpt \\
        [--domains tof,depth_scale,far] [--fruit 20] [--views 3] [--test 200] [--test-views 2] [--draws 5]
        [--base-count 400] [--json out.json]

The domains are models of what a user's capture does differently, not of a measured camera:

- ``tof``: `datasets.synthetic.tof` views (a time-of-flight camera's mixed pixels against a background 6–40 cm
  behind, a mask 2 px generous, range noise 1.5–10 mm at 1 m as sunlight varies) of ellipsoids of semi-axes
  26–45 mm at 0.9–1.9 m; each fruit's views ±0.15 m about its distance, in new orientations.
- ``depth_scale``: the `realistic` scenes seen by a stereo camera whose depth reads 3 % long (a baseline or focal
  calibration off by 3 %: every back-projected point moves out along its ray, so volumes read ≈ 9 % large).
- ``far``: the `realistic` scenes at 1.3–2.0 m, beyond the 0.3–1.3 m the regressor was trained on.

For each of ``--draws`` sets of ``--fruit`` calibration fruit, three calibrations are scored on the same test fruit:
the base (no update), one learned from scratch on the few fruit (what README's ``--calibrate`` on measured fruit did
before: now refused below 30 fruit) and the few-shot update (`trainers.few_shot`). Printed per domain and method:
MRVE of the calibrated volumes, their median calibrated / true and the 90 % intervals' coverage, as the mean
over draws [min–max].
"""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from greenhouse_vision.datasets.crops import Crop  # noqa: E402
from greenhouse_vision.datasets.synthetic import SceneConfig, generate_crop, named_set  # noqa: E402
from greenhouse_vision.datasets.synthetic.realistic import render_views  # noqa: E402
from greenhouse_vision.datasets.synthetic.sets import rendered_to_crop  # noqa: E402
from greenhouse_vision.datasets.synthetic.tof import tof_view  # noqa: E402
from greenhouse_vision.trainers.calibration import (  # noqa: E402
    ENSEMBLE,
    apply_calibrations,
    calibrate,
    ensemble_rows,
    uncertainty_summary,
)
from greenhouse_vision.trainers.evaluation import build_methods, evaluate_crops  # noqa: E402
from greenhouse_vision.trainers.few_shot import few_shot  # noqa: E402

DOMAINS = ("tof", "depth_scale", "far")
DEPTH_SCALE = 1.03


def tof_fruit(views: int, seed: int, index: int) -> list[Crop]:
    rng = np.random.default_rng(seed * 1_000_003 + index)
    semiaxes = np.sort(rng.uniform(0.026, 0.045) * rng.uniform(0.85, 1.0, 3))[::-1]
    middle = rng.uniform(1.05, 1.75)
    crops = []
    for view in range(views):
        distance = float(np.clip(middle + rng.uniform(-0.15, 0.15), 0.9, 1.9))
        sigma, back = rng.uniform(0.0015, 0.010), rng.uniform(0.06, 0.4)
        seen = tof_view(rng, semiaxes, distance, sigma=sigma, back=back, generous=2)
        crops.append(
            Crop(
                points=seen.points.astype(np.float32),
                volume=seen.volume,
                pixels=seen.pixels,
                fruit="apple",
                object_id=f"tof-{index:05d}",
                frame_id=f"{view:02d}",
            )
        )
    return crops


def realistic_fruit(domain: str, views: int, seed: int, index: int) -> list[Crop]:
    generator = torch.Generator().manual_seed(seed * 1_000_003 + index)
    fruit = ("tomato", "tangerine")[int(torch.randint(2, (), generator=generator))]
    base = named_set("realistic")
    distance = (1.3, 2.0) if domain == "far" else base.distance
    scene = SceneConfig(fruit=fruit, distance=distance, mask=base.mask)
    crops = []
    for view, rendered in enumerate(render_views(scene, views, generator=generator)):
        crop = rendered_to_crop(rendered, f"{domain}-{index:05d}")
        crop.frame_id = f"{view:02d}"
        if domain == "depth_scale":  # the same rays, each range read 3 % long
            crop.points = crop.points * DEPTH_SCALE
            crop.center = crop.center * DEPTH_SCALE
        crops.append(crop)
    return crops


def domain_crops(domain: str, views: int, seed: int, start: int, count: int) -> list[Crop]:
    make = partial(tof_fruit, views, seed) if domain == "tof" else partial(realistic_fruit, domain, views, seed)
    return [crop for i in range(count) for crop in make(start + i)]


def scores(calibrations, rows) -> dict[str, dict]:
    rows = [dict(r) for r in rows]
    apply_calibrations(rows, calibrations)
    if ENSEMBLE in calibrations:
        rows += ensemble_rows(rows, calibrations)
    summary = uncertainty_summary(rows)
    out = {}
    for method, metrics in summary.items():
        mine = [r for r in rows if r["method"] == method and r["found"] and np.isfinite(r["calibrated_cm3"])]
        ratio = float(np.median([r["calibrated_cm3"] / r["true_volume_cm3"] for r in mine])) if mine else np.nan
        out[method] = {"mrve": metrics["mrve_calibrated"], "ratio": ratio, "coverage": metrics["coverage"]}
    return out


def _cell(values: list[dict], key: str) -> str:
    column = np.array([v[key] for v in values], dtype=np.float64)
    if len(column) == 1:
        return f"{column[0]:.3f}"
    return f"{column.mean():.3f} [{column.min():.3f}–{column.max():.3f}]"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", required=True, help="e.g. ransac,pointnet2=RUN/checkpoints/best.ckpt")
    parser.add_argument("--domains", default=",".join(DOMAINS))
    parser.add_argument("--fruit", type=int, default=20, help="calibration fruit per draw")
    parser.add_argument("--views", type=int, default=3, help="views of each calibration fruit")
    parser.add_argument("--test", type=int, default=200, help="test fruit per domain")
    parser.add_argument("--test-views", type=int, default=2)
    parser.add_argument("--draws", type=int, default=5, help="independent sets of calibration fruit")
    parser.add_argument("--base-count", type=int, default=400, help="realistic crops of the base calibration")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args(argv)
    domains = [d.strip() for d in args.domains.split(",") if d.strip()]
    unknown = sorted(set(domains) - set(DOMAINS))
    if unknown:
        parser.error(f"unknown domains {unknown}; valid: {list(DOMAINS)}")
    methods = build_methods(args.methods)
    spec = named_set("realistic")
    base_crops = [generate_crop(spec, args.seed, i) for i in range(args.base_count)]
    base = calibrate(evaluate_crops(base_crops, methods, seed=args.seed, progress=False))
    report = {"args": vars(args), "domains": {}}
    for domain in domains:
        test = domain_crops(domain, args.test_views, args.seed, 100_000, args.test)
        pool = domain_crops(domain, args.views, args.seed, 0, args.fruit * args.draws)
        test_rows = evaluate_crops(test, methods, seed=args.seed, progress=False)
        pool_rows = evaluate_crops(pool, methods, seed=args.seed + 1, progress=False)
        results = {"base": [scores(base, test_rows)], "scratch": [], "few_shot": []}
        for draw in range(args.draws):
            mine = {f"{domain}-{i:05d}" for i in range(draw * args.fruit, (draw + 1) * args.fruit)}
            rows = [r for r in pool_rows if r["object_id"] in mine]
            try:
                results["scratch"].append(scores(calibrate(rows), test_rows))
            except ValueError as error:
                print(f"  draw {draw}: no calibration from scratch ({error})")
            results["few_shot"].append(scores(few_shot(base, rows), test_rows))
        report["domains"][domain] = results
        names = list(results["base"][0])
        print(f"\n**{domain}** — {args.test} test fruit × {args.test_views} views; ", end="")
        print(f"{args.draws} draws of {args.fruit} fruit × {args.views} views\n")
        print("| method | calibration | MRVE | median calibrated / true | 90 % coverage |")
        print("|---|---|---|---|---|")
        for name in names:
            for kind, label in (("base", "base (realistic)"), ("scratch", "from scratch"), ("few_shot", "few-shot")):
                values = [r[name] for r in results[kind] if name in r]
                if values:
                    cells = " | ".join(_cell(values, k) for k in ("mrve", "ratio", "coverage"))
                    print(f"| {name} | {label} | {cells} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

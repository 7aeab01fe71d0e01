"""Evaluate volume methods on crops, or run a fitter study from a config.

gv-evaluate --data DIR --methods ransac,llsq,direct [--iterations 1000] [--threshold 0.001]
            [--json out.json] [--csv per_crop.csv] [--yield-report OUT_DIR]
gv-evaluate --synthetic noisy_segment [--count 500] --methods ransac,pointnet2=RUN/checkpoints/best.ckpt
gv-evaluate --synthetic realistic --methods ransac --set fitter.free_space=none fitter.restarts=3
gv-evaluate --config fit/thesis_tables [--set data.count=50]
gv-evaluate --classifier RUN/checkpoints/best.ckpt --images DIR_OR_LABELS_CSV [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

ENSEMBLE = "ensemble"  # trainers.calibration.ENSEMBLE, named here so that parsing needs no torch import
UNCERTAINTY_KEYS = (
    "coverage",
    "sharpness",
    "mrve_calibrated",
    "flagged_rate",
    "outside_rate",
    "widest10_error_share",
    "top10_error_share",
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="gv-evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", help="crop directory (.npz / .ply / .pcd, searched recursively)")
    source.add_argument("--config", help="a study config, e.g. configs/fit/thesis_tables.yaml")
    source.add_argument("--classifier", metavar="CKPT", help="a mildew classifier checkpoint (with --images)")
    parser.add_argument("--images", help="image folder or labels.csv for --classifier")
    source.add_argument(
        "--synthetic",
        metavar="SET",
        help="a named synthetic set: noisy_segment, realsense_segment, realsense_clutter, ... (a wrong name lists "
        "all), or several, comma-separated",
    )
    parser.add_argument("--count", type=int, default=500, help="crops of each --synthetic set (default 500)")
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the --synthetic set (training's test seed)")
    parser.add_argument(
        "--sensor",
        metavar="JSON",
        help="realistic --synthetic sets only: the same scenes under another camera model, as JSON of the fields "
        'it changes: the D435 model\'s (e.g. \'{"grazing_law": "nguyen"}\') or, for the time-of-flight sets, '
        "the ToF model's (e.g. '{\"ambient\": 4}'); docs/methods/sensor.md",
    )
    add_set_argument(
        parser,
        "the hard fitter's settings as fitter.KEY=VALUE (every one, with its help: docs/methods/ransac.md; "
        "'none' for an unset value), or with --config the study config's overrides (YAML values)",
    )
    parser.add_argument(
        "--methods", default="ransac,llsq,direct", help="comma-separated fitters and LABEL=CHECKPOINT regressors"
    )
    parser.add_argument("--iterations", type=int, help="RANSAC hypotheses per cloud (default 1000)")
    parser.add_argument(
        "--test-rotations",
        type=int,
        metavar="K",
        help="PointNet++ regressors average K rolls of each crop (default: the checkpoint's setting)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        help="RANSAC threshold in metres: the largest noise scale of ransac's marginal score (default 0.003) or, "
        "with --scoring count, the inlier threshold",
    )
    add_ransac_arguments(parser)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write per-method metrics here")
    parser.add_argument("--csv", help="write one row per crop and method here")
    parser.add_argument(
        "--yield-report",
        metavar="OUT_DIR",
        help="per-object volumes over frames, per-frame totals, total relative error and a plot (needs object ids)",
    )
    uncertainty = parser.add_argument_group("uncertainty (docs/methods/uncertainty.md)")
    uncertainty.add_argument(
        "--calibrate",
        metavar="OUT.json",
        help="learn each method's error model (and, with two or more methods, the ensemble's) on these crops, "
        "which need known volumes, and write it here; with --calibration BASE.json: update BASE to these crops "
        "instead (few-shot: a bias and an interval width per method, from 10-20 measured fruit, several views each; "
        "docs/methods/uncertainty.md)",
    )
    uncertainty.add_argument(
        "--calibration",
        metavar="FILE.json",
        help="a --calibrate file: every calibrated method's rows get a 90 %% interval, std and coverage; "
        "the method 'ensemble' becomes available (with --calibrate: the calibration to update)",
    )
    uncertainty.add_argument(
        "--bias-model",
        choices=("distance", "features", "constant", "none"),
        default="distance",
        help="--calibrate's model of each method's bias: linear in the log distance (default), in every "
        "uncertainty feature (tighter on data like the calibration crops, worse off them), one constant, or none",
    )
    uncertainty.add_argument(
        "--ignore-features",
        metavar="NAMES",
        help="comma-separated uncertainty features --calibrate must not read (e.g. log_scale: an ablation, or a "
        "feature your runtime does not give); names as in docs/methods/uncertainty.md",
    )
    uncertainty.add_argument(
        "--independent-members",
        action="store_true",
        help="--calibrate's ensemble weighs its members by their σ alone, as if their errors were independent "
        "(default: by σ and the correlation of their errors on the calibration crops)",
    )
    uncertainty.add_argument(
        "--flag-width",
        type=float,
        default=1.0,
        help="flag crops whose 90 %% interval is wider than this fraction of their volume (default 1.0)",
    )
    uncertainty.add_argument("--reliability-plot", metavar="PNG", help="write a reliability diagram of the intervals")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    args.fitter = {}
    if not args.config:
        try:
            args.fitter = fitter_overrides(args.set)
        except ValueError as error:
            parser.error(str(error))
    return args


def add_set_argument(parser, help: str, metavar: str = "KEY=VALUE") -> None:
    """``--set ENTRY ...`` (repeatable, each entry ``KEY=VALUE``), read back by `fitter_overrides`."""
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar=metavar, help=help)


def fitter_overrides(entries) -> dict:
    """``["fitter.KEY=VALUE", ...]`` → the hard fitter's settings, each parsed to its type and checked against its
    bounds (`FitterSettings.parse`); ValueError naming the entry for anything else."""
    from greenhouse_vision.models.fitter import FitterSettings

    out = {}
    for entry in entries or ():
        key, sep, value = str(entry).partition("=")
        if not sep or not key.startswith("fitter."):
            raise ValueError(f"--set {entry!r}: expected fitter.KEY=VALUE, KEY one of {FitterSettings.names()}")
        out[key.removeprefix("fitter.")] = FitterSettings.parse(key.removeprefix("fitter."), value)
    return out


def add_ransac_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scoring``, ``--no-segment``, ``--fruit``, ``--restarts``, ``--max-crop-extent``, ``--rescale-window``,
    ``--grazing``, ``--no-geometric``, ``--roundness`` and ``--roundness-noise``: the hard fitter's options (read
    back by `ransac_options`)."""
    parser.add_argument(
        "--scoring",
        choices=("marginal", "count"),
        help="ransac's hypothesis score: marginal over noise scales up to --threshold (default) or the thesis's "
        "inlier count at --threshold",
    )
    parser.add_argument(
        "--no-segment",
        dest="segment",
        action="store_false",
        help="ransac fits every point of the crop (default: its largest connected component near the centre, "
        "for crops from detector boxes)",
    )
    parser.add_argument("--segment", action="store_true", default=True, help=argparse.SUPPRESS)  # the default
    parser.add_argument(
        "--fruit",
        choices=("any", "tomato", "tangerine", "apple", "none"),
        help="ransac's semi-axis bounds from this fruit's plausible sizes (default any; none: no bounds)",
    )
    parser.add_argument(
        "--restarts",
        type=_positive_int,
        help="ransac answers with the median-volume fit of this many independent fits per crop (default 1; more "
        "cost proportionally more time; docs/results.md measures what they buy)",
    )
    parser.add_argument(
        "--max-crop-extent",
        type=_extent,
        metavar="FACTOR",
        help="ransac drops ellipsoids wider or taller than FACTOR x the crop's angular extent, as seen from the "
        "camera (default 1.3: a fruit does not reach far past its box); 'none' for crops that are not camera "
        "views of the whole fruit",
    )
    parser.add_argument(
        "--rescale-window",
        type=_window,
        metavar="FACTOR",
        help="where a crop's noise is wider than --threshold lets it show, ransac reads it again within FACTOR x "
        "the threshold and refines at that noise (default 3; 1: never)",
    )
    parser.add_argument(
        "--grazing",
        type=_unit_interval,
        metavar="G",
        help="ransac's noise model: the depth error along each ray grows as 1 + G (1/cos - 1) with the incidence "
        "angle (default 1: the Sampson distance; 0: a depth image whose error does not grow at the silhouette, "
        "where it then runs along the skin)",
    )
    parser.add_argument(
        "--no-geometric",
        dest="geometric",
        action="store_false",
        default=None,
        help="ransac without its final robust geometric refinement on the crop's points within the threshold (what "
        "it costs and buys on each set: docs/results.md)",
    )
    parser.add_argument(
        "--roundness",
        type=_extent,
        metavar="SIGMA",
        help="ransac's round-fruit prior on the depth a view cannot see: the spread (log) among fruit of the depth "
        "through the centre over the silhouette's mean radius (default 0.1, tomatoes and tangerines); a far, noisy "
        "fit is drawn towards the silhouette's sphere by the share its own uncertainty leaves; 'none': the fit's "
        "own depth",
    )
    parser.add_argument(
        "--roundness-noise",
        type=_number(lambda value: 0 < value < float("inf"), "a positive number"),
        metavar="K",
        help="with --roundness: the factor by which the depth's uncertainty exceeds the fit's covariance "
        "(correlated stereo errors; default 3)",
    )


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _extent(text: str) -> float | str:
    if text.lower() == "none":
        return "none"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got {text!r}")
    return value


def _number(accepts, expected: str):
    """An argparse type: a float for which ``accepts(value)`` holds, else "expected <expected>, got ..."."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not accepts(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


_unit_interval = _number(lambda value: 0 <= value <= 1, "a number in [0, 1]")
_window = _number(lambda value: 1 <= value < float("inf"), "a number >= 1")


def ransac_options(args: argparse.Namespace) -> dict:
    """`RansacEllipsoid` keyword arguments from the flags of `add_ransac_arguments`."""
    options = {"segment": args.segment}
    if args.scoring:
        options["scoring"] = args.scoring
    if args.fruit:
        options["fruit"] = None if args.fruit == "none" else args.fruit
    if getattr(args, "restarts", None):
        options["restarts"] = args.restarts
    extent = getattr(args, "max_crop_extent", None)
    if extent is not None:
        options["max_crop_extent"] = None if extent == "none" else extent
    if getattr(args, "rescale_window", None) is not None:
        options["rescale_window"] = args.rescale_window
    if getattr(args, "grazing", None) is not None:
        options["grazing"] = args.grazing
    if getattr(args, "geometric", None) is False:
        options["geometric"] = False
    roundness = getattr(args, "roundness", None)
    if roundness is not None:
        options["roundness"] = None if roundness == "none" else roundness
    if getattr(args, "roundness_noise", None) is not None:
        options["roundness_noise"] = args.roundness_noise
    options.update(getattr(args, "fitter", None) or {})  # --set fitter.KEY=VALUE: any setting, last word
    return options


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    args = parse_args(argv)
    # imported after parsing, so that --help answers at once (torch and Lightning take seconds to import)
    from greenhouse_vision.datasets.crops import load_crops
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.models import list_models
    from greenhouse_vision.preprocess import units_problem
    from greenhouse_vision.trainers.calibration import (
        apply_calibrations,
        distance_table,
        ensemble_rows,
        reliability_figure,
        uncertainty_summary,
    )
    from greenhouse_vision.trainers.config import load_config
    from greenhouse_vision.trainers.evaluation import (
        build_methods,
        evaluate_crops,
        markdown_table,
        summarize,
        write_outputs,
    )
    from greenhouse_vision.trainers.fit_study import FitStudyConfig, run_fit_study

    if args.classifier:
        return _classify(args)
    if args.config:
        try:
            study = load_config(args.config, FitStudyConfig, args.set)
        except (FileNotFoundError, ValueError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        run_fit_study(study, progress=not args.no_progress)
        return 0
    try:
        _check_outputs(args)  # before the work: a bad output path must not throw a finished evaluation away
        ransac = ransac_options(args)
        names = [n.strip() for n in args.methods.split(",") if n.strip()]
        calibrations = _read_calibration(args, names)
        wants_ensemble = ENSEMBLE in names
        if wants_ensemble:  # the ensemble is made from its members' rows: evaluate those
            names = [n for n in names if n != ENSEMBLE]
            absent = [m for m in calibrations[ENSEMBLE].report["members"] if m not in _labels(names)]
            fitters = [m for m in absent if m in list_models("fitter")]
            if len(fitters) < len(absent):
                wanted = [m for m in absent if m not in fitters]
                raise ValueError(f"the ensemble's members {wanted} are regressors: add {wanted[0]}=CKPT to --methods")
            names += fitters
        methods = build_methods(names, args.iterations, args.threshold, args.test_rotations, ransac=ransac)
        sensor = _sensor(args)
        if args.synthetic:  # one set, or several comma-separated (--count crops of each), e.g. to calibrate
            specs = [named_set(name.strip()) for name in args.synthetic.split(",") if name.strip()]
            crops = [generate_crop(spec, args.data_seed, i, sensor=sensor) for spec in specs for i in range(args.count)]
            skipped, source = [], f"synthetic {args.synthetic} (seed {args.data_seed})"
            if sensor is not None:
                source += f", sensor {args.sensor}"
        else:
            crops, skipped = load_crops(args.data)
            source = args.data
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for crop in crops:
        problem = units_problem(crop.points)
        if problem is not None:
            logging.warning("%s: %s", crop.path or crop.object_id, problem)
    if not crops:
        print(f"no readable crops under {args.data} ({len(skipped)} unreadable)", file=sys.stderr)
        return 1
    balls = [c for c in crops if c.reference_diameter is not None]
    reference = _reference_balls(balls) if balls else None
    crops = [c for c in crops if c.reference_diameter is None]
    if not crops:
        print(f"{len(balls)} reference balls and no fruit crops under {args.data}")
        if args.json:
            write_outputs([], {}, args.json, None, {"data": source, "reference_balls": reference})
        return 0
    rows = evaluate_crops(crops, methods, args.batch_size, args.seed, progress=not args.no_progress)
    extra = {"data": source, "num_crops": len(crops), "skipped_files": skipped}
    if reference is not None:
        extra["reference_balls"] = reference
    if args.calibrate:
        try:
            calibrations = _write_calibration(rows, args, extra, calibrations)
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    if calibrations:
        apply_calibrations(rows, calibrations, args.flag_width)
        if wants_ensemble or (args.calibrate and ENSEMBLE in calibrations):
            rows += ensemble_rows(rows, calibrations, args.flag_width)
    summary = summarize(rows)
    print(markdown_table(summary, title=f"{len(crops)} crops from {source} ({len(skipped)} unreadable, skipped)"))
    if calibrations:
        intervals = uncertainty_summary(rows)
        for method, metrics in intervals.items():
            summary[method].update(metrics)
        print()
        title = "90 % intervals" + (" (in-sample: on the crops that calibrated them)" if args.calibrate else "")
        print(markdown_table(intervals, UNCERTAINTY_KEYS, title=title))
        print()
        print(distance_table(rows))
        if args.reliability_plot:
            figure = reliability_figure(rows)
            Path(args.reliability_plot).parent.mkdir(parents=True, exist_ok=True)
            figure.savefig(args.reliability_plot, dpi=120)
            print(f"wrote {args.reliability_plot}")
    write_outputs(rows, summary, args.json, args.csv, extra)
    if args.yield_report:
        from greenhouse_vision.trainers.yield_report import write_yield, yield_markdown, yield_report

        report = yield_report(rows)
        print(yield_markdown(report))
        paths = write_yield(report, rows, args.yield_report)
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _reference_balls(balls) -> dict:
    """Each reference ball fit as a sphere, printed, and the capture's depth scale from them."""
    from greenhouse_vision.models.fitter.sphere import reference_report

    report = reference_report(balls)
    print(report.pop("markdown") + "\n")
    return report


def _sensor(args):
    """The camera-model fields ``--sensor`` changes (of the `D435` model, or of `ToF` for time-of-flight sets), or
    None; a clear ValueError for what cannot work."""
    if args.sensor is None:
        return None
    from greenhouse_vision.datasets.synthetic import named_set
    from greenhouse_vision.datasets.synthetic.sets import check_sensor_fields

    if not args.synthetic:
        raise ValueError("--sensor renders --synthetic sets: it cannot change crops read from --data")
    try:
        fields = json.loads(args.sensor)
    except json.JSONDecodeError as error:
        raise ValueError(f"--sensor must be a JSON object of camera-model fields: {error}") from None
    if not isinstance(fields, dict):
        raise ValueError(f"--sensor must be a JSON object of camera-model fields, got {args.sensor!r}")
    for name in args.synthetic.split(","):
        if name.strip():
            check_sensor_fields(named_set(name.strip()), fields)
    return fields


def _labels(names: list[str]) -> list[str]:
    return [n.split("=", 1)[0].strip() for n in names]


def _read_calibration(args, names: list[str]) -> dict:
    """The --calibration file's calibrations (empty without one); refuses an ensemble without one."""
    from greenhouse_vision.calibration_files import load_calibrations

    if not args.calibration:
        if ENSEMBLE in names:
            raise ValueError("the ensemble weighs its members by calibrated errors: give --calibration FILE.json")
        return {}
    calibrations, extra = load_calibrations(args.calibration)
    if ENSEMBLE in names and ENSEMBLE not in calibrations:
        raise ValueError(f"{args.calibration} has no ensemble: calibrate two or more methods together")
    fitting = set(_labels(names)) | set(calibrations[ENSEMBLE].report["members"] if ENSEMBLE in names else ())
    if "ransac" in fitting:
        from greenhouse_vision.calibration_files import fitter_settings_notes

        for note in fitter_settings_notes(args.calibration, calibrations, extra, _fitter_settings(args)):
            logging.warning("%s", note)
    return calibrations


def _fitter_settings(args) -> dict:
    """Every setting of the hard fitter this run fits with (the defaults, then the flags)."""
    from greenhouse_vision.models.fitter import DEFAULTS

    settings = {**DEFAULTS, **ransac_options(args)}
    if args.threshold is not None:
        settings["threshold"] = args.threshold
    if args.iterations is not None:
        settings["num_hypotheses"] = args.iterations
    return settings


def _write_calibration(rows, args, extra, base: dict) -> dict:
    """--calibrate: a calibration learned on ``rows``, or with ``base`` (--calibration) ``base`` updated to them."""
    from greenhouse_vision.calibration_files import save_calibrations
    from greenhouse_vision.trainers.calibration import calibrate
    from greenhouse_vision.trainers.few_shot import MIN_FRUIT, few_shot, fruit_keys

    fruit = len(set(fruit_keys([r for r in rows if r["found"] and math.isfinite(r["true_volume_cm3"])])))
    if base:
        calibrations = few_shot(base, rows)
        extra = {**extra, "few_shot_of": str(args.calibration)}
    elif fruit < MIN_FRUIT:
        raise ValueError(
            f"--calibrate: {fruit} measured fruit are too few to learn a calibration from scratch (≥ {MIN_FRUIT}: "
            "its bias and σ models would fit these fruit, not your camera). Update one instead: add "
            "--calibration BASE.json (e.g. the README's synthetic calibration) for a few-shot bias and width per method"
        )
    else:
        ignore = [name.strip() for name in (args.ignore_features or "").split(",") if name.strip()]
        correlated = not getattr(args, "independent_members", False)
        calibrations = calibrate(rows, location=args.bias_model, ignore=ignore, correlated=correlated)
    # every one of the fitter's settings, so that an ensemble loaded from this file fits its crops as they were
    # calibrated, whatever later versions take as their defaults
    extra = {**extra, "methods": args.methods, "fitter_settings": {"ransac": _fitter_settings(args)}}
    extra["member_identities"] = _identities(args.methods)  # so that a model other than these is warned about
    save_calibrations(calibrations, args.calibrate, extra)
    for name, calibration in calibrations.items():
        report = calibration.report
        if "few_shot" in report and base:
            shot = report["few_shot"]
            members = f", members {report['members']}" if name == ENSEMBLE else ""
            print(
                f"updated {name} on {shot['fruit']} fruit ({shot['crops']} crops): bias {shot['bias']:+.3f} (log; "
                f"{shot['raw_bias']:+.3f} before shrinkage), interval width × {shot['width']:.2f}{members}"
            )
            continue
        print(
            f"calibrated {name} on {calibration.count} crops: bias {report['bias']:+.3f} (log), "
            f"median σ {report['median_sigma']:.3f}, in-sample coverage {report['coverage']:.3f}"
        )
    print(f"wrote {args.calibrate}")
    return calibrations


def _identities(methods: str) -> dict[str, str]:
    """``{label: identity}`` of every ``LABEL=MODEL_FILE`` or shipped model in ``--methods`` (`model_identity`)."""
    from greenhouse_vision.api import model_identity
    from greenhouse_vision.resources import SHIPPED_MODELS, shipped

    identities = {}
    for entry in (m.strip() for m in methods.split(",")):
        if entry in SHIPPED_MODELS:  # the shipped regressor, by name
            entry = f"{entry}={shipped(entry, 'ckpt')}"
        if "=" in entry:
            label, path = entry.split("=", 1)
            identity = model_identity(path)
            if identity:
                identities[label.strip()] = identity
    return identities


def check_writable(flag: str, path: str | Path, folder: bool = False) -> None:
    """Refuse, before any work, an output that cannot be written: ``path`` (a file, or with ``folder`` a folder)
    is created where missing (its folders, not the file) and a scratch file written and removed beside it.

    Raises:
        ValueError: naming ``flag``: a folder given for a file or a file for a folder, or a place not writable.
    """
    import tempfile

    path = Path(path)
    if folder and path.is_file():
        raise ValueError(f"{flag} {path} is a file; give a folder")
    if not folder and path.is_dir():
        raise ValueError(f"{flag} {path} is a folder; give a file name, e.g. {path / 'out.json'}")
    place = path if folder else path.parent
    try:
        place.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=place, prefix=".gv-write-check-"):
            pass
    except OSError as error:
        raise ValueError(f"{flag} {path} cannot be written ({error.strerror or error}); nothing was run") from error


def _check_outputs(args) -> None:
    """Output paths that cannot be written are refused before any work is done."""
    for flag, value in (("--json", args.json), ("--csv", args.csv), ("--calibrate", args.calibrate)):
        if value:
            check_writable(flag, value)
    if args.yield_report:
        check_writable("--yield-report", args.yield_report, folder=True)


def _classify(args) -> int:
    from greenhouse_vision.datasets.leaves import check_image_source
    from greenhouse_vision.trainers.mildew import classification_markdown, classify_images

    if not args.images:
        print("error: --classifier needs --images DIR_OR_CSV", file=sys.stderr)
        return 2
    try:
        check_image_source(args.images)  # before the model loads: a photo is not a labelled set
        result = classify_images(args.classifier, args.images, args.batch_size, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(classification_markdown(result["metrics"], args.images))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

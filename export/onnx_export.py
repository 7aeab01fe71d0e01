"""Checkpoint → one ONNX file with our metadata, checked by ``onnx.checker`` and against torch on onnxruntime.

The task comes from the checkpoint. The regressor is exported with a dynamic batch and point count
(``points (B, N, 3)`` metres + ``mask (B, N)``, N from 9 to 4096) and returns ``volume (B,)`` in m³ (and
``semiaxes (B, 3)`` in metres when it has that head); a classifier with a dynamic batch (``image (B, 3, S, S)``
normalised RGB) returns ``probabilities (B, 2)``. torch's dynamo exporter is tried first, the TorchScript
exporter is the fallback.
"""

from __future__ import annotations

import contextlib
import io
import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from greenhouse_vision.export import metadata as meta
from greenhouse_vision.preprocess import MIN_POINTS, normalise_images, resize_mode

__all__ = [
    "MAX_POINTS",
    "Exportable",
    "ExportResult",
    "ParityCase",
    "ParityError",
    "from_checkpoint",
    "from_config",
    "export_onnx",
    "check_parity",
    "format_report",
]

log = logging.getLogger(__name__)

MAX_POINTS = 4096
MIN_OPSET = 13  # the oldest opset whose operators (e.g. Unsqueeze with axes as input) our graphs use
EXPORTERS = ("auto", "dynamo", "torchscript")


class ParityError(AssertionError):
    """onnxruntime and torch disagree beyond the tolerances."""


# a regressor's graph outputs, in this order where it has them (the uncertainty head's scale: an error-bar feature)
VOLUME_OUTPUTS = {"volume": ["B"], "semiaxes": ["B", 3], "log_volume_scale": ["B"]}


class _VolumeGraph(nn.Module):
    """The regressor's dict output as a tuple of named tensors (ONNX graphs return positional outputs)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, points, mask, colors=None):
        out = self.model(points, mask, colors)
        return tuple(out[name] for name in VOLUME_OUTPUTS if name in out)


class _HybridGraph(nn.Module):
    """The hybrid's network and head around its fitter, as two independent parts of one graph.

    Part 1, ``points, mask`` → ``point_weights``, ``threshold`` and the head's inputs ``features`` and
    ``regression_log_volume``; the runtime's numpy fitter (`models.fitter.soft`) turns the weights into an
    ellipsoid; part 2, those head inputs + ``num_valid`` + the fit's statistics → ``volume`` with the learned
    correction and gate. ONNX inputs are all required, so each run feeds placeholders to the part it does not
    need (a 9-point cloud for the network in the second run): the network runs once per crop batch.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(
        self,
        points,
        mask,
        head_features,
        head_regression_log_volume,
        num_valid,
        fit_volume,
        fit_volume_std,
        fit_semiaxes,
        fit_num_inliers,
        fit_found,
    ):
        parts = self.model.network(points, mask)
        statistics = (fit_volume, fit_volume_std, fit_semiaxes, fit_num_inliers, fit_found)
        log_volume, _ = self.model.combine(head_features, head_regression_log_volume, num_valid, *statistics)
        regression_log = parts.regression["log_volume"]
        return parts.weights, parts.threshold, parts.context, regression_log, torch.exp(log_volume) * 1e-6


_HEAD_INPUTS = [
    {"name": "head_features", "shape": ["B", 64], "dtype": "float32"},
    {"name": "head_regression_log_volume", "shape": ["B"], "dtype": "float32"},
    {"name": "num_valid", "shape": ["B"], "dtype": "float32"},
    {"name": "fit_volume", "shape": ["B"], "dtype": "float32"},
    {"name": "fit_volume_std", "shape": ["B"], "dtype": "float32"},
    {"name": "fit_semiaxes", "shape": ["B", 3], "dtype": "float32"},
    {"name": "fit_num_inliers", "shape": ["B"], "dtype": "float32"},
    {"name": "fit_found", "shape": ["B"], "dtype": "bool"},
]


class _ClassifierGraph(nn.Module):
    """Logits → softmax probabilities, so the runtime needs no post-processing."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image):
        return self.model(image).softmax(dim=1)


@dataclass
class Exportable:
    """A network wrapped for export, with its example inputs and the metadata the ONNX file will carry."""

    module: nn.Module
    task: str
    input_names: list[str]
    output_names: list[str]
    example: tuple[torch.Tensor, ...]
    metadata: dict = field(default_factory=dict)

    def dynamic_shapes(self) -> tuple[dict, ...]:
        """Batch ``B`` and point count ``N`` dynamic wherever the metadata's input shapes name them."""
        dims = {"B": torch.export.Dim("B", min=1, max=1024), "N": torch.export.Dim("N", min=MIN_POINTS, max=MAX_POINTS)}
        return tuple(
            {axis: dims[d] for axis, d in enumerate(spec["shape"]) if d in dims} for spec in self.metadata["inputs"]
        )

    def dynamic_axes(self) -> dict[str, dict[int, str]]:
        specs = self.metadata["inputs"] + self.metadata["outputs"]
        return {spec["name"]: {axis: d for axis, d in enumerate(spec["shape"]) if d in ("B", "N")} for spec in specs}


@dataclass
class ExportResult:
    path: Path
    exporter: str
    seconds: float
    nodes: int
    size_bytes: int
    fallback_reason: str | None = None


@dataclass
class ParityCase:
    """One parity input: max |onnxruntime − torch| per output (volume in cm³, semi-axes in mm)."""

    label: str
    max_abs_diff: dict[str, float]
    passed: bool
    argmax_equal: bool | None = None


def _volume_preprocessing(model: nn.Module, use_colors: bool) -> dict:
    return {
        "num_points": int(getattr(model, "num_points", 0) or 0) or None,
        "min_points": MIN_POINTS,
        "max_points": MAX_POINTS,
        "centring": "centroid of the valid points, inside the model (no scaling: size is kept)",
        "subsample": "a random subset of num_points when a crop has more",
        "padding": getattr(model, "padding", "mask"),
        "test_rotations": int(getattr(model, "test_rotations", 1)),  # rolls averaged inside the graph
        "colors": "RGB in [0, 1]" if use_colors else None,
    }


def _hybrid_exportable(model: nn.Module, source: str, config: dict, trained: bool) -> Exportable:
    if getattr(model.encoder, "use_colors", False) or model.fitter.sampling != "uniform":
        raise ValueError(f"{source}: the runtime runs colour-free hybrids with uniform sampling only")
    points, mask = _example_clouds([(2, 64)], seed=0)[0]
    inputs = [
        {"name": "points", "shape": ["B", "N", 3], "dtype": "float32"},
        {"name": "mask", "shape": ["B", "N"], "dtype": "bool"},
        *_HEAD_INPUTS,
    ]
    outputs = [
        {"name": "point_weights", "shape": ["B", "N"], "dtype": "float32"},
        {"name": "threshold", "shape": ["B"], "dtype": "float32"},
        {"name": "features", "shape": ["B", 64], "dtype": "float32"},
        {"name": "regression_log_volume", "shape": ["B"], "dtype": "float32"},
        {"name": "volume", "shape": ["B"], "dtype": "float32"},
    ]
    return Exportable(
        module=_HybridGraph(model).eval(),
        task="volume",
        input_names=[i["name"] for i in inputs],
        output_names=[o["name"] for o in outputs],
        example=(points, mask, *_example_fit(points, mask, seed=0)),
        metadata={
            "task": "volume",
            "inputs": inputs,
            "outputs": outputs,
            "preprocessing": _volume_preprocessing(model, False),
            "hybrid": {
                "fitter": model.fitter.settings(),
                "passes": "run 1 on the crop (head inputs ignored) → point_weights, threshold, features, "
                "regression_log_volume; soft RANSAC in numpy on the crop with those → its statistics; run 2 with "
                "them, the features and num_valid (and a 9-point placeholder cloud) → volume",
            },
            "class_names": [],
            "units": {"points": "m", "volume": "m^3", "threshold": "m", "fit_volume": "m^3", "fit_semiaxes": "m"},
            **_common_metadata(config, source, trained),
        },
    )


def _example_fit(points: torch.Tensor, mask: torch.Tensor, seed: int) -> tuple[torch.Tensor, ...]:
    """Plausible head inputs and fit statistics for a batch (every other cloud without a fit), for tracing and
    parity."""
    generator = torch.Generator().manual_seed(seed)
    batch = len(points)
    features = torch.rand(batch, 64, generator=generator)
    regression = torch.log(torch.full((batch,), 100.0)) + 0.3 * torch.randn(batch, generator=generator)
    num_valid = mask.sum(1).float()
    volume = (50 + 150 * torch.rand(batch, generator=generator)) * 1e-6
    semiaxes = (0.02 + 0.02 * torch.rand(batch, 3, generator=generator)).sort(-1, descending=True).values
    inliers = num_valid * (0.5 + 0.5 * torch.rand(batch, generator=generator))
    found = torch.arange(batch) % 2 == 0
    return features, regression, num_valid, volume, 0.05 * volume, semiaxes, inliers, found


def _volume_exportable(loaded) -> Exportable:
    model, source, config, trained = loaded.network, loaded.source, loaded.hparams["config"], loaded.trained
    if hasattr(model, "network") and hasattr(model, "combine"):
        return _hybrid_exportable(model, source, config, trained)
    use_colors = bool(getattr(model, "use_colors", False))
    wrapped = _VolumeGraph(model).eval()
    example_points, example_mask = _example_clouds([(2, 64)], seed=0)[0]
    inputs = [
        {"name": "points", "shape": ["B", "N", 3], "dtype": "float32"},
        {"name": "mask", "shape": ["B", "N"], "dtype": "bool"},
    ]
    example = (example_points, example_mask)
    if use_colors:
        inputs.append({"name": "colors", "shape": ["B", "N", 3], "dtype": "float32"})
        example = (*example, torch.rand(2, 64, 3))
    with torch.no_grad():
        names = [name for name in VOLUME_OUTPUTS if name in wrapped.model(*example)]
    outputs = [{"name": name, "shape": VOLUME_OUTPUTS[name], "dtype": "float32"} for name in names]
    return Exportable(
        module=wrapped,
        task="volume",
        input_names=[i["name"] for i in inputs],
        output_names=[o["name"] for o in outputs],
        example=example,
        metadata={
            "task": "volume",
            "inputs": inputs,
            "outputs": outputs,
            "preprocessing": _volume_preprocessing(model, use_colors),
            "class_names": [],
            "units": {"points": "m", "volume": "m^3", "semiaxes": "m", "log_volume_scale": "log of a fraction"},
            **_common_metadata(config, source, trained),
        },
    )


def _mildew_exportable(loaded) -> Exportable:
    model, hparams, source, trained = loaded.network, loaded.hparams, loaded.source, loaded.trained
    size = int(hparams["image_size"])
    if not trained:  # random weights: give batch norm realistic statistics first
        _calibrate_batchnorm(model, size)
        model.eval()
    return Exportable(
        module=_ClassifierGraph(model).eval(),
        task="mildew",
        input_names=["image"],
        output_names=["probabilities"],
        example=(torch.randn(2, 3, size, size),),
        metadata={
            "task": "mildew",
            "inputs": [{"name": "image", "shape": ["B", 3, size, size], "dtype": "float32"}],
            "outputs": [{"name": "probabilities", "shape": ["B", 2], "dtype": "float32"}],
            "preprocessing": {
                "image_size": size,
                "resize": resize_mode(hparams.get("resize")),
                "color": "RGB",
                "scale": 1 / 255,
                "mean": list(hparams["mean"]),
                "std": list(hparams["std"]),
                "layout": "NCHW",
            },
            "class_names": list(hparams["class_names"]),
            "units": {"probabilities": "softmax over class_names"},
            "decision_threshold": float(hparams.get("decision_threshold", 0.5)),
            **_common_metadata(hparams.get("config") or {}, source, trained),
        },
    )


def _common_metadata(config: dict, source: str, trained: bool) -> dict:
    from greenhouse_vision.trainers.checkpoints import package_version
    from greenhouse_vision.trainers.config import config_digest

    return {
        "model": config.get("model", {}),
        "trained": trained,
        "source": source,
        "package_version": package_version(),
        "config_digest": config_digest(config),
    }


# task → how its trained model becomes an exportable graph (the task table's export column)
_EXPORTABLES = {"volume": _volume_exportable, "mildew": _mildew_exportable}


def _exportable(loaded) -> Exportable:
    if loaded.task not in _EXPORTABLES:
        raise ValueError(f"{loaded.source}: cannot export task {loaded.task!r}; valid tasks: {sorted(_EXPORTABLES)}")
    exportable = _EXPORTABLES[loaded.task](loaded)
    if getattr(loaded, "calibration", None):  # the checkpoint's own intervals travel to the robot
        exportable.metadata["calibration"] = loaded.calibration
    return exportable


def from_checkpoint(path: str | Path, test_rotations: int | None = None) -> Exportable:
    """The network of one of our checkpoints, wrapped for export (task read from the checkpoint);
    ``test_rotations`` overrides a PointNet++ regressor's test-time rolls (an inference setting)."""
    from greenhouse_vision.resources import file_sha256
    from greenhouse_vision.trainers.tasks import load_model

    exportable = _exportable(load_model(path, test_rotations=test_rotations))
    exportable.metadata["checkpoint_sha256"] = file_sha256(path)  # the model's identity (calibrations check it)
    return exportable


def from_config(path: str | Path, overrides: list[str] | None = None) -> Exportable:
    """The network a training config builds (random weights unless ``model.checkpoint_path``): for timing."""
    from greenhouse_vision.trainers.runner import load_run_config
    from greenhouse_vision.trainers.tasks import build_untrained

    loaded = build_untrained(load_run_config(path, overrides or []))
    loaded.source = str(path)
    return _exportable(loaded)


@torch.no_grad()
def _calibrate_batchnorm(model: nn.Module, image_size: int, batches: int = 3, seed: int = 0) -> None:
    """Give a randomly initialised network batch-norm statistics from random images.

    With untouched running statistics (mean 0, variance 1) a deep untrained network's activations grow layer
    by layer (EfficientNetV2-L reaches logits of 1e11), which is neither what a trained model computes nor
    something float32 parity can be checked on; a few training-mode passes make its numerics realistic.
    """
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None  # cumulative average over the calibration batches
    from greenhouse_vision.datasets.leaves import IMAGENET_MEAN, IMAGENET_STD

    rng = np.random.default_rng(seed)
    size = min(image_size, 256)
    model.train()
    for _ in range(batches):
        images = list(rng.integers(0, 256, (4, size, size, 3), dtype=np.uint8))  # like the parity inputs
        model(torch.from_numpy(normalise_images(images, IMAGENET_MEAN, IMAGENET_STD)))
    model.eval()


def export_onnx(exportable: Exportable, out: str | Path, opset: int = 18, exporter: str = "auto") -> ExportResult:
    """Write ``exportable`` to ``out`` (one file, metadata attached) and run ``onnx.checker`` (full check)."""
    import onnx

    if exporter not in EXPORTERS:
        raise ValueError(f"unknown exporter {exporter!r}; valid exporters: {list(EXPORTERS)}")
    newest = onnx.defs.onnx_opset_version()
    if not isinstance(opset, int) or not MIN_OPSET <= opset <= newest:
        raise ValueError(f"opset must be an integer from {MIN_OPSET} to {newest} (this onnx's newest), got {opset!r}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    used, reason = exporter, None
    if exporter in ("auto", "dynamo"):
        try:
            _export_dynamo(exportable, out, opset)
            used = "dynamo"
        except Exception as error:  # noqa: BLE001 - any dynamo failure falls back to the TorchScript exporter
            if exporter == "dynamo":
                raise
            reason = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
            warnings.warn(f"dynamo exporter failed ({reason}); falling back to the TorchScript exporter", stacklevel=2)
            used = "torchscript"
    if used == "torchscript":
        _export_torchscript(exportable, out, opset)
    proto = onnx.load(str(out))
    # the opset the graph really uses (an exporter may write a newer one than asked), never just the request
    written = max((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), default=opset)
    if written != opset:
        warnings.warn(f"asked for opset {opset}; the {used} exporter wrote opset {written}", stacklevel=2)
    _strip_node_metadata(proto.graph)  # the exporter's per-node stack traces: over half the file, of no use to a robot
    del proto.metadata_props[:]
    for key, value in meta.encode(exportable.metadata | {"exporter": used, "opset": written}).items():
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(out))
    onnx.checker.check_model(str(out), full_check=True)
    nodes = len(proto.graph.node) + sum(len(f.node) for f in proto.functions)
    return ExportResult(out, used, time.perf_counter() - start, nodes, out.stat().st_size, reason)


def _strip_node_metadata(graph) -> None:
    """Drop every node's ``metadata_props`` (the dynamo exporter's source locations and stack traces), in
    subgraphs too; the model's own metadata is set after."""
    for node in graph.node:
        del node.metadata_props[:]
        for attribute in node.attribute:
            if attribute.HasField("g"):
                _strip_node_metadata(attribute.g)
            for subgraph in attribute.graphs:
                _strip_node_metadata(subgraph)


def _export_dynamo(exportable: Exportable, out: Path, opset: int) -> None:
    _torch_export(exportable, out, opset, dynamo=True)


def _export_torchscript(exportable: Exportable, out: Path, opset: int) -> None:
    _torch_export(exportable, out, opset, dynamo=False)


def _torch_export(exportable: Exportable, out: Path, opset: int, dynamo: bool) -> None:
    if dynamo:
        options = {"dynamic_shapes": exportable.dynamic_shapes(), "external_data": False, "verbose": False}
    else:
        options = {"dynamic_axes": exportable.dynamic_axes()}
    # the exporters print their progress and warn about renamed dynamic axes; keep the CLI's output readable
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        torch.onnx.export(
            exportable.module,
            exportable.example,
            str(out),
            dynamo=dynamo,
            input_names=exportable.input_names,
            output_names=exportable.output_names,
            opset_version=opset,
            **options,
        )


def _example_clouds(shapes: list[tuple[int, int]], seed: int, ragged: bool = False) -> list[tuple]:
    """Noisy partial ellipsoid surfaces 0.5–1.5 m away, like fruit crops: ``(points, mask)`` per shape."""
    generator = torch.Generator().manual_seed(seed)
    clouds = []
    for batch, count in shapes:
        direction = torch.randn(batch, count, 3, generator=generator)
        direction = direction / direction.norm(dim=-1, keepdim=True)
        direction[..., 2] = -direction[..., 2].abs()  # the half facing the camera
        semiaxes = 0.02 + 0.03 * torch.rand(batch, 1, 3, generator=generator)
        center = torch.tensor([0.0, 0.0, 0.5]) + torch.rand(batch, 1, 3, generator=generator) * torch.tensor(
            [0.2, 0.2, 1.0]
        )
        points = center + direction * semiaxes + 0.001 * torch.randn(batch, count, 3, generator=generator)
        mask = torch.ones(batch, count, dtype=torch.bool)
        if ragged:
            for i in range(batch):
                valid = max(MIN_POINTS, count - i * count // batch)
                mask[i, valid:] = False
                points[i, valid:] = 0.0
        clouds.append((points, mask))
    return clouds


def check_parity(
    exportable: Exportable, path: str | Path, rtol: float = 1e-3, atol: float = 1e-4, seed: int = 0
) -> list[ParityCase]:
    """Compare onnxruntime (CPU) with torch on several batch sizes (and point counts); raise on failure.

    Volumes are compared in cm³, semi-axes in mm, probabilities as they are; classifiers must also agree on
    the argmax.
    """
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    cases = []
    scales = {"volume": 1e6, "semiaxes": 1e3, "threshold": 1e3}  # cm³, mm; others as they are
    for label, inputs in _PARITY_INPUTS[exportable.task](exportable, seed):
        with torch.no_grad():
            expected = exportable.module(*inputs)
        expected = [t.numpy() for t in (expected if isinstance(expected, tuple) else (expected,))]
        feeds = {name: t.numpy() for name, t in zip(exportable.input_names, inputs)}
        got = session.run(exportable.output_names, feeds)
        diffs, passed = {}, True
        for name, want, have in zip(exportable.output_names, expected, got):
            want, have = want * scales.get(name, 1.0), have * scales.get(name, 1.0)
            diffs[name] = float(np.abs(want - have).max())
            passed &= bool(np.allclose(have, want, rtol=rtol, atol=atol))
        argmax = None
        if "probabilities" in exportable.output_names:  # a classifier must also pick the same class
            index = exportable.output_names.index("probabilities")
            argmax = bool((expected[index].argmax(1) == got[index].argmax(1)).all())
            passed &= argmax
        cases.append(ParityCase(label, diffs, passed, argmax))
    failed = [c for c in cases if not c.passed]
    if failed:
        raise ParityError(
            "onnxruntime differs from torch beyond rtol "
            f"{rtol}, atol {atol}: " + "; ".join(f"{c.label}: max |diff| {c.max_abs_diff}" for c in failed)
        )
    return cases


def _image_parity_inputs(exportable: Exportable, seed: int):
    size = exportable.example[0].shape[-1]
    rng = np.random.default_rng(seed)
    preprocessing = exportable.metadata["preprocessing"]
    for batch in (1, 3):
        images = rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
        tensor = torch.from_numpy(normalise_images(list(images), preprocessing["mean"], preprocessing["std"]))
        yield f"batch {batch}, {size}×{size}", (tensor,)


def _cloud_parity_inputs(exportable: Exportable, seed: int):
    shapes = [(1, MIN_POINTS), (3, 130), (2, 830), (1, MAX_POINTS)]
    clouds = [(f"batch {b}, N {n}", c) for (b, n), c in zip(shapes, _example_clouds(shapes, seed))]
    clouds.append(("batch 4, N 300 ragged mask", _example_clouds([(4, 300)], seed + 1, ragged=True)[0]))
    clouds.append(("8 realistic crops", _realistic_clouds(exportable, seed)))
    for index, (label, (points, mask)) in enumerate(clouds):
        inputs = (points, mask)
        if "head_features" in exportable.input_names:
            inputs = (*inputs, *_example_fit(points, mask, seed + index))
        if "colors" in exportable.input_names:
            inputs = (*inputs, torch.rand(*points.shape, generator=torch.Generator().manual_seed(seed)))
        yield label, inputs


def _realistic_clouds(exportable: Exportable, seed: int, count: int = 8):
    """``count`` crops of the `realistic` set (a fruit at 0.3–1.3 m with its clutter, the D435 model), fed as the
    runtime feeds them: a graph can agree on the fixture's blobs and differ on real-looking crops."""
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set
    from greenhouse_vision.preprocess import pad_crops

    spec = named_set("realistic")
    crops = [generate_crop(spec, 1000 + seed, i).points.astype(np.float32) for i in range(count)]
    preprocessing = exportable.metadata["preprocessing"]
    points, mask = pad_crops(crops, preprocessing.get("num_points"), seed, preprocessing.get("padding", "mask"))
    return torch.from_numpy(points), torch.from_numpy(mask)


# task → the inputs its graph is checked on
_PARITY_INPUTS = {"volume": _cloud_parity_inputs, "mildew": _image_parity_inputs}


def format_report(result: ExportResult, cases: list[ParityCase] | None, task: str) -> str:
    """Human-readable summary of an export and its parity check."""
    lines = [
        f"exported {result.path} ({result.size_bytes / 2**20:.1f} MiB) with the {result.exporter} exporter "
        f"in {result.seconds:.1f} s, {result.nodes} nodes"
    ]
    if result.fallback_reason:
        lines.append(f"  (dynamo failed: {result.fallback_reason})")
    if cases:
        units = {"volume": "cm³", "semiaxes": "mm", "threshold": "mm"}
        lines.append("parity with torch on onnxruntime CPU (max |difference|):")
        for case in cases:
            diffs = ", ".join(f"{k} {v:.2e} {units.get(k, '')}".rstrip() for k, v in case.max_abs_diff.items())
            extra = "" if case.argmax_equal is None else f", argmax {'identical' if case.argmax_equal else 'DIFFERS'}"
            status = "ok" if case.passed else "FAIL"
            lines.append(f"  {case.label:<28} {diffs}{extra}  {status}")
        worst = {k: max(c.max_abs_diff[k] for c in cases) for k in cases[0].max_abs_diff}
        lines.append("  worst: " + ", ".join(f"{k} {v:.2e} {units.get(k, '')}".rstrip() for k, v in worst.items()))
    return "\n".join(lines)

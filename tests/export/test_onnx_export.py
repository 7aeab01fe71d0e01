import warnings

import numpy as np
import onnx
import pytest
import torch

import greenhouse_vision.export.onnx_export as onnx_export
from greenhouse_vision.export.metadata import decode
from greenhouse_vision.export.onnx_export import ParityError, check_parity, export_onnx, from_checkpoint, from_config
from greenhouse_vision.export_cli import main
from greenhouse_vision.trainers.checkpoints import read_checkpoint
from greenhouse_vision.trainers.config import config_digest

from .conftest import ROOT

pytestmark = pytest.mark.slow  # trains, exports or times models


def _props(path) -> dict:
    return decode({p.key: p.value for p in onnx.load(str(path)).metadata_props})


def test_volume_export_dynamic_batch_and_points(volume_onnx, volume_checkpoint):
    exportable, result = volume_onnx
    assert result.exporter == "dynamo" and result.nodes > 0 and result.path.stat().st_size == result.size_bytes
    onnx.checker.check_model(str(result.path), full_check=True)
    cases = check_parity(exportable, result.path)
    labels = [c.label for c in cases]
    for count in (9, 130, 830):
        assert any(f"N {count}" in label for label in labels)
    assert "8 realistic crops" in labels  # real-looking crops, not only the fixture's blobs
    graph = onnx.load(str(result.path)).graph  # the exporter's per-node stack traces are dropped
    assert len(graph.node) > 100 and not any(node.metadata_props for node in graph.node)
    assert all(c.passed and c.max_abs_diff["volume"] <= 1e-3 for c in cases)  # cm³
    assert all(c.max_abs_diff["log_volume_scale"] <= 1e-4 for c in cases)  # the uncertainty head's, in the graph
    meta = _props(result.path)
    hparams = read_checkpoint(volume_checkpoint)["hyper_parameters"]
    assert meta["task"] == "volume" and meta["trained"] is True
    assert meta["preprocessing"]["num_points"] == hparams["num_points"] == 64
    assert meta["preprocessing"]["padding"] == "repeat" and meta["preprocessing"]["test_rotations"] == 3
    assert meta["units"]["volume"] == "m^3"
    assert [i["name"] for i in meta["inputs"]] == ["points", "mask"]
    assert [o["name"] for o in meta["outputs"]] == ["volume", "semiaxes", "log_volume_scale"]
    assert meta["config_digest"] == config_digest(hparams["config"])
    assert meta["package_version"] and meta["exporter"] == "dynamo"


def test_classifier_export_parity_and_metadata(mildew_onnx, mildew_checkpoint):
    exportable, result = mildew_onnx
    cases = check_parity(exportable, result.path)
    assert [c.label.split(",")[0] for c in cases] == ["batch 1", "batch 3"]
    assert all(c.argmax_equal and c.max_abs_diff["probabilities"] <= 1e-4 for c in cases)
    meta = _props(result.path)
    assert meta["task"] == "mildew"
    assert meta["class_names"] == ["healthy", "powdery_mildew"]
    assert meta["preprocessing"]["image_size"] == 64 and len(meta["preprocessing"]["mean"]) == 3
    assert 0.0 < meta["decision_threshold"] < 1.0
    assert meta["model"]["name"] == "yolov8n_cls"


def test_torchscript_fallback_when_dynamo_fails(volume_checkpoint, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("simulated dynamo failure")

    monkeypatch.setattr(onnx_export, "_export_dynamo", broken)
    exportable = from_checkpoint(volume_checkpoint)
    with pytest.warns(UserWarning, match="falling back to the TorchScript exporter"):
        result = export_onnx(exportable, tmp_path / "fallback.onnx")
    assert result.exporter == "torchscript" and "simulated dynamo failure" in result.fallback_reason
    assert all(c.passed for c in check_parity(exportable, result.path))
    assert _props(result.path)["exporter"] == "torchscript"
    with pytest.raises(RuntimeError, match="simulated"):
        export_onnx(exportable, tmp_path / "strict.onnx", exporter="dynamo")


def test_parity_failure_is_reported(volume_onnx):
    exportable, result = volume_onnx
    model = exportable.module.model
    original = model.head[-1].bias.detach().clone()
    try:
        with torch.no_grad():
            model.head[-1].bias += 0.1  # torch now differs from the exported file
        with pytest.raises(ParityError, match="differs from torch"):
            check_parity(exportable, result.path)
    finally:
        with torch.no_grad():
            model.head[-1].bias.copy_(original)


def test_untrained_export_from_config(tmp_path):
    overrides = ["data.image_size=64", "model.name=yolov8n_cls"]
    exportable = from_config(ROOT / "configs" / "mildew" / "quick.yaml", overrides)
    result = export_onnx(exportable, tmp_path / "untrained.onnx")
    meta = _props(result.path)
    assert meta["trained"] is False and meta["preprocessing"]["image_size"] == 64


def test_cli_prints_parity_and_timing(volume_checkpoint, tmp_path, capsys):
    out = tmp_path / "cli.onnx"
    args = ["onnx", "--ckpt", str(volume_checkpoint), "--out", str(out), "--opset", "18", "--test-rotations", "1"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "dynamo exporter" in printed and "nodes" in printed and "N 830" in printed and "worst" in printed
    assert _props(out)["preprocessing"]["test_rotations"] == 1  # the checkpoint's 3 overridden
    config = str(ROOT / "configs" / "volume" / "pointnet2.yaml")
    assert main(["onnx", "--config", config, "--out", str(out), "--test-rotations", "2"]) == 2
    assert "set model.args.test_rotations" in capsys.readouterr().err
    assert main(["onnx", "--ckpt", str(volume_checkpoint), "--out", str(out), "--test-rotations", "0"]) == 2
    assert "test_rotations must be ≥ 1" in capsys.readouterr().err


@pytest.mark.parametrize(
    "content, message",
    [(None, "does not exist"), (b"not a checkpoint", "not a readable PyTorch checkpoint")],
)
def test_cli_bad_checkpoint(tmp_path, capsys, content, message):
    path = tmp_path / "model.ckpt"
    if content is not None:
        path.write_bytes(content)
    assert main(["onnx", "--ckpt", str(path), "--out", str(tmp_path / "x.onnx")]) == 2
    assert message in capsys.readouterr().err


def test_foreign_checkpoint(tmp_path):
    path = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"lr": 1}}, path)
    with pytest.raises(ValueError, match="not written by greenhouse-vision"):
        from_checkpoint(path)


def test_unknown_exporter(volume_onnx, tmp_path):
    with pytest.raises(ValueError, match="valid exporters"):
        export_onnx(volume_onnx[0], tmp_path / "x.onnx", exporter="tensorrt")


def test_example_clouds_are_fruit_like():
    ((points, mask),) = onnx_export._example_clouds([(2, 50)], 0)
    ((ragged_points, ragged_mask),) = onnx_export._example_clouds([(3, 40)], 0, ragged=True)
    assert mask.all() and points.shape == (2, 50, 3)
    assert (points[..., 2] > 0.4).all() and (points[..., 2] < 1.6).all()  # metres in front of the camera
    assert ragged_mask.sum(1).tolist() == [40, 27, 14]
    assert np.all(ragged_points[~ragged_mask].numpy() == 0)


def test_dynamo_warnings_do_not_leak(volume_onnx, tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        export_onnx(volume_onnx[0], tmp_path / "quiet.onnx")
    assert not [w for w in caught if "fall" in str(w.message)]

"""Tiny trained checkpoints (one optimiser step each) and their ONNX exports, shared by the export tests."""

from pathlib import Path

import pytest

from greenhouse_vision.export.onnx_export import export_onnx, from_checkpoint
from greenhouse_vision.trainers.runner import train as run_training

ROOT = Path(__file__).resolve().parents[2]
COMMON = [
    "trainer.accelerator=cpu",
    "trainer.devices=1",
    "trainer.enable_progress_bar=false",
    "trainer.num_sanity_val_steps=0",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=1",
    "trainer.limit_val_batches=1",
]
# With the density filter of the shipped configs, so its kNN / sort / topk export with a dynamic point count.
TINY_POINTNET = (
    "model.args={stages: [[16, 0.012, 8, [8, 16]], [8, 0.03, 8, [16, 16]]], global_widths: [16, 32], "
    "head_widths: [16], density_filter: 2.0, test_rotations: 3, uncertainty_head: true}"
)


@pytest.fixture(scope="session")
def volume_checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("volume_run")
    overrides = [
        f"output_dir={out}",
        "data.synthetic.train_count=16",
        "data.synthetic.val_count=8",
        "data.synthetic.test_count=8",
        "data.num_points=64",
        "data.batch_size=8",
        "optim.warmup_steps=1",
        TINY_POINTNET,
        *COMMON,
    ]
    metrics = run_training(ROOT / "configs" / "volume" / "pointnet2.yaml", overrides)
    return Path(metrics["run_dir"]) / "checkpoints" / "best.ckpt"


@pytest.fixture(scope="session")
def leaf_folder(tmp_path_factory) -> Path:
    from greenhouse_vision.datasets.synthetic.leaves import SyntheticLeafSpec, write_synthetic_leaves

    root = tmp_path_factory.mktemp("export_leaves")
    return write_synthetic_leaves(root, SyntheticLeafSpec(count=24, image_size=80), progress=False)


@pytest.fixture(scope="session")
def mildew_checkpoint(tmp_path_factory, leaf_folder) -> Path:
    out = tmp_path_factory.mktemp("mildew_run")
    overrides = [
        f"output_dir={out}",
        f"data.source={leaf_folder}",
        "data.image_size=64",
        "data.batch_size=4",
        "data.num_workers=0",
        "model.name=yolov8n_cls",
        *COMMON,
    ]
    metrics = run_training(ROOT / "configs" / "mildew" / "quick.yaml", overrides)
    return Path(metrics["run_dir"]) / "checkpoints" / "best.ckpt"


@pytest.fixture(scope="session")
def volume_onnx(volume_checkpoint, tmp_path_factory):
    exportable = from_checkpoint(volume_checkpoint)
    result = export_onnx(exportable, tmp_path_factory.mktemp("onnx") / "volume.onnx")
    return exportable, result


@pytest.fixture(scope="session")
def mildew_onnx(mildew_checkpoint, tmp_path_factory):
    exportable = from_checkpoint(mildew_checkpoint)
    result = export_onnx(exportable, tmp_path_factory.mktemp("onnx") / "mildew.onnx")
    return exportable, result

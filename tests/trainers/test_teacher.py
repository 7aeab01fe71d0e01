from pathlib import Path

import numpy as np
import pytest
import torch

import greenhouse_vision.trainers.teacher as teacher_module
from greenhouse_vision.datasets.crops import Crop
from greenhouse_vision.datasets.synthetic import generate_crop, named_set
from greenhouse_vision.trainers.runner import load_run_config
from greenhouse_vision.trainers.teacher import TeacherConfig, pseudo_label
from greenhouse_vision.trainers.volume import VolumeTask

ROOT = Path(__file__).resolve().parents[2]


def _crops(count=10):
    return [generate_crop(named_set("noisy_segment"), 5, i) for i in range(count)]


def _plane():
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-0.03, 0.03, (60, 2)), np.full(60, 1.0)]
    return Crop(points=points, volume=1e-4)


def test_pseudo_labels_are_cached_and_invalidated(tmp_path, monkeypatch):
    calls = []
    original = teacher_module._fit_all
    monkeypatch.setattr(teacher_module, "_fit_all", lambda *a, **k: calls.append(1) or original(*a, **k))
    config = TeacherConfig(enabled=True, args={"threshold": 5e-4, "num_hypotheses": 200}, cache_dir=str(tmp_path))
    crops, truth = _crops(), [c.volume for c in _crops()]
    stats = pseudo_label(crops, config, progress=False)
    assert not stats.cached and len(calls) == 1 and Path(stats.path).is_file()
    volumes = [c.volume for c in crops]
    relative = np.abs(np.asarray(volumes) - truth) / truth
    assert np.median(relative) < 0.1 and all(0 < c.extra["label_weight"] <= 1 for c in crops)
    again = _crops()
    assert pseudo_label(again, config, progress=False).cached and len(calls) == 1
    assert [c.volume for c in again] == volumes
    other = TeacherConfig(enabled=True, args={"threshold": 1e-3, "num_hypotheses": 200}, cache_dir=str(tmp_path))
    assert not pseudo_label(_crops(), other, progress=False).cached and len(calls) == 2


def test_crops_without_a_fit_get_weight_zero_and_labelled_fraction(tmp_path):
    crops = _crops(4) + [_plane()]
    truth = crops[0].volume
    config = TeacherConfig(enabled=True, labelled_fraction=0.2, cache_dir=str(tmp_path))
    stats = pseudo_label(crops, config, progress=False)
    assert stats.labelled == 1 and crops[0].volume == truth and crops[0].extra["label_weight"] == 1.0
    assert stats.without_fit == 1 and crops[-1].extra["label_weight"] == 0.0 and crops[-1].volume is None


def test_loss_ignores_zero_weight_crops():
    config = load_run_config(ROOT / "configs" / "volume" / "pointnet2.yaml", ["data.num_points=64"])
    task = VolumeTask.from_config(config)
    out = {"log_volume": torch.log(torch.tensor([100.0, 50.0, 80.0]))}
    batch = {"volume": torch.tensor([100e-6, float("nan"), 40e-6]), "weight": torch.tensor([1.0, 0.0, 0.0])}
    batch["semiaxes"] = torch.full((3, 3), float("nan"))
    assert float(task.loss(out, batch)) == pytest.approx(0.0, abs=1e-6)
    batch["weight"] = torch.tensor([1.0, 0.0, 1.0])
    assert float(task.loss(out, batch)) == pytest.approx(float(np.log(2)) / 2, rel=1e-5)


def test_bad_teacher_settings():
    with pytest.raises(ValueError, match="valid teachers"):
        TeacherConfig(fitter="llsq")
    with pytest.raises(ValueError, match="labelled_fraction"):
        TeacherConfig(labelled_fraction=1.5)


def test_train_set_draws_train_and_val_from_a_named_set(tmp_path):
    from greenhouse_vision.trainers.volume import VolumeDataModule

    config = load_run_config(
        ROOT / "configs" / "volume" / "pointnet2_teacher.yaml",
        [
            "data.synthetic.train_set=noisy_segment",
            "data.synthetic.train_count=6",
            "data.synthetic.val_count=3",
            "data.num_points=64",
            f"teacher.cache_dir={tmp_path}",
        ],
    )
    module = VolumeDataModule(config.data, config.teacher)
    module.setup("fit")
    assert len(module.train_set) == 6 and len(module.val_set) == 3
    assert module.pseudo_label_stats["train"].crops == 6 and len(list(tmp_path.glob("ransac-*.npz"))) == 2
    with pytest.raises(ValueError, match="unknown synthetic set 'bogus'"):
        load_run_config(ROOT / "configs" / "volume" / "pointnet2.yaml", ["data.synthetic.train_set=bogus"])


def test_the_hard_teachers_label_of_a_crop_does_not_depend_on_its_batch(tmp_path):
    """Each crop is fitted from its own seed (its points and the teacher's seed), so a crop's label is the same
    whatever the batch size or its position in it."""
    args = {"threshold": 5e-4, "num_hypotheses": 200}
    labels = []
    for batch_size in (1, 4):
        config = TeacherConfig(
            enabled=True, args=args, batch_size=batch_size, cache_dir=str(tmp_path / f"b{batch_size}")
        )
        crops = _crops(6)
        pseudo_label(crops, config, progress=False)
        labels.append([c.volume for c in crops])
    assert labels[0] == labels[1] and len(set(labels[0])) == 6

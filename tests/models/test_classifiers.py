import pytest
import torch

from greenhouse_vision.models import build_model, list_models
from greenhouse_vision.models.classifiers import CLASSIFIER_FAMILIES
from greenhouse_vision.models.yolo_cls import YoloClassifier

EXPECTED = {
    "yolov8n_cls",
    "yolov8s_cls",
    "yolov8m_cls",
    "efficientnet_v2_l",
    "efficientnet_b3",
    "efficientnet_b4",
    "resnet34",
    "resnet152",
    "mobilenetv3_small",
    "mobilenetv3_large",
}


def test_registry_holds_the_ten_classifiers():
    assert set(list_models("classifier")) == EXPECTED == set(CLASSIFIER_FAMILIES)


def test_yolov8_cls_parameter_counts_match_the_published_models():
    # ultralytics reports 2.7 M / 6.4 M / 17.0 M parameters for YOLOv8n/s/m-cls at 1000 classes; derived from
    # yolov8-cls.yaml (depth 0.33/0.33/0.67, width 0.25/0.50/0.75, max 1024 channels) and pinned.
    counts = {s: sum(p.numel() for p in YoloClassifier(s, 1000).parameters()) for s in "nsm"}
    assert counts == {"n": 2_719_288, "s": 6_361_736, "m": 17_053_336}


@pytest.mark.parametrize("name", list_models("classifier"))
def test_every_classifier_runs_forward_at_a_small_size(name):
    model = build_model(name, num_classes=2).eval()
    with torch.no_grad():
        logits = model(torch.rand(1, 3, 64, 64))
    assert logits.shape == (1, 2) and torch.isfinite(logits).all()


def test_user_checkpoint_loads_and_mismatch_is_clear(tmp_path):
    model = build_model("yolov8n_cls", num_classes=2)
    path = tmp_path / "weights.pt"
    torch.save({"state_dict": model.state_dict()}, path)
    again = build_model("yolov8n_cls", num_classes=2, checkpoint_path=str(path))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))
    with pytest.raises(ValueError, match="do not fit"):
        build_model("mobilenetv3_small", num_classes=2, checkpoint_path=str(path))
    with pytest.raises(FileNotFoundError):
        build_model("resnet34", checkpoint_path=str(tmp_path / "none.pt"))
    with pytest.raises(ValueError, match="valid scales"):
        YoloClassifier("x")

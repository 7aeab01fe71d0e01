"""Image classifiers for powdery mildew: native YOLOv8-cls and timm backbones, one registry.

Every model is built from scratch (``pretrained=False``; nothing is downloaded) and may load a user's weights
from ``checkpoint_path`` (a plain ``state_dict``, a dict holding one under ``state_dict`` / ``model``, or
one of our Lightning checkpoints). ``forward`` returns logits ``(B, num_classes)``.
"""

from __future__ import annotations

from torch import nn

from greenhouse_vision.models.checkpoint import load_weights
from greenhouse_vision.models.registry import register_model
from greenhouse_vision.models.yolo_cls import YoloClassifier

__all__ = ["TIMM_NAMES", "CLASSIFIER_FAMILIES", "build_timm"]

# our registry name → timm architecture
TIMM_NAMES = {
    "efficientnet_v2_l": "efficientnetv2_l",
    "efficientnet_b3": "efficientnet_b3",
    "efficientnet_b4": "efficientnet_b4",
    "resnet34": "resnet34",
    "resnet152": "resnet152",
    "mobilenetv3_small": "mobilenetv3_small_100",
    "mobilenetv3_large": "mobilenetv3_large_100",
}
# registry name → family ("yolo" trains at lr 0.01, "timm" at 0.001 in the reference thesis)
CLASSIFIER_FAMILIES = {**{f"yolov8{s}_cls": "yolo" for s in "nsm"}, **dict.fromkeys(TIMM_NAMES, "timm")}


def build_timm(name: str, num_classes: int = 2, checkpoint_path: str | None = None, **kwargs) -> nn.Module:
    """A timm model by our registry name, from scratch (``pretrained=False``), optionally with user weights."""
    import timm  # lazy: the volume track does not need it

    model = timm.create_model(TIMM_NAMES[name], pretrained=False, num_classes=num_classes, **kwargs)
    return load_weights(model, checkpoint_path) if checkpoint_path else model


def _register_timm(name: str) -> None:
    def factory(num_classes: int = 2, checkpoint_path: str | None = None, **kwargs) -> nn.Module:
        return build_timm(name, num_classes, checkpoint_path, **kwargs)

    factory.__name__ = name
    factory.__doc__ = f"timm ``{TIMM_NAMES[name]}`` from scratch (``pretrained=False``)."
    register_model(name, kind="classifier")(factory)


def _register_yolo(scale: str) -> None:
    def factory(num_classes: int = 2, checkpoint_path: str | None = None, dropout: float = 0.0) -> nn.Module:
        model = YoloClassifier(scale, num_classes, dropout=dropout)
        return load_weights(model, checkpoint_path) if checkpoint_path else model

    factory.__name__ = f"yolov8{scale}_cls"
    factory.__doc__ = f"Native YOLOv8{scale}-cls (`models.yolo_cls.YoloClassifier`)."
    register_model(f"yolov8{scale}_cls", kind="classifier")(factory)


for _scale in "nsm":
    _register_yolo(_scale)
for _name in TIMM_NAMES:
    _register_timm(_name)

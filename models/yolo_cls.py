"""A native YOLOv8 classification network (``yolov8{n,s,m}-cls``), no ultralytics dependency.

Re-implements the published architecture (ultralytics ``yolov8-cls.yaml``): a Conv-BN-SiLU / C2f backbone with
four stride-2 stages and a ``Classify`` head (1×1 Conv to 1280 channels, global average pool, dropout, linear).
The n/s/m scales multiply depth (repeats) and width (channels, rounded to multiples of 8, capped at 1024).
At 1000 classes ``yolov8n_cls`` has 2 719 288 parameters, the 2.7 M published for YOLOv8n-cls.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["YOLO_SCALES", "ConvBNSiLU", "Bottleneck", "C2f", "Classify", "YoloClassifier"]

# scale: (depth multiple, width multiple, max channels), from yolov8-cls.yaml
YOLO_SCALES = {"n": (0.33, 0.25, 1024), "s": (0.33, 0.50, 1024), "m": (0.67, 0.75, 1024)}
# backbone: (kind, base channels, repeats); every "conv" is 3×3 stride 2
_BACKBONE = (
    ("conv", 64, 1),
    ("conv", 128, 1),
    ("c2f", 128, 3),
    ("conv", 256, 1),
    ("c2f", 256, 6),
    ("conv", 512, 1),
    ("c2f", 512, 6),
    ("conv", 1024, 1),
    ("c2f", 1024, 3),
)


def _divisible(value: float, divisor: int = 8) -> int:
    return int(math.ceil(value / divisor) * divisor)


class ConvBNSiLU(nn.Module):
    """Conv2d (no bias, 'same' padding) → BatchNorm (eps 1e-3, momentum 0.03, as ultralytics) → SiLU."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 1, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=1e-3, momentum=0.03)
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(self.conv(x)))


class Bottleneck(nn.Module):
    """Two 3×3 ConvBNSiLU with a residual connection when shapes allow."""

    def __init__(self, c_in: int, c_out: int, shortcut: bool = True, expansion: float = 1.0):
        super().__init__()
        hidden = int(c_out * expansion)
        self.cv1 = ConvBNSiLU(c_in, hidden, 3)
        self.cv2 = ConvBNSiLU(hidden, c_out, 3)
        self.add = shortcut and c_in == c_out

    def forward(self, x: Tensor) -> Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C2f(nn.Module):
    """CSP bottleneck with two convolutions: split, ``n`` bottlenecks, concatenate every intermediate."""

    def __init__(self, c_in: int, c_out: int, n: int = 1, shortcut: bool = True, expansion: float = 0.5):
        super().__init__()
        self.hidden = int(c_out * expansion)
        self.cv1 = ConvBNSiLU(c_in, 2 * self.hidden, 1)
        self.cv2 = ConvBNSiLU((2 + n) * self.hidden, c_out, 1)
        self.m = nn.ModuleList(Bottleneck(self.hidden, self.hidden, shortcut) for _ in range(n))

    def forward(self, x: Tensor) -> Tensor:
        parts = list(self.cv1(x).chunk(2, dim=1))
        for block in self.m:
            parts.append(block(parts[-1]))
        return self.cv2(torch.cat(parts, dim=1))


class Classify(nn.Module):
    """1×1 ConvBNSiLU to 1280 channels, global average pool, dropout, linear → logits."""

    def __init__(self, c_in: int, num_classes: int, hidden: int = 1280, dropout: float = 0.0):
        super().__init__()
        self.conv = ConvBNSiLU(c_in, hidden, 1)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.drop = nn.Dropout(dropout)
        self.linear = nn.Linear(hidden, num_classes)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(self.drop(self.pool(self.conv(x)).flatten(1)))


class YoloClassifier(nn.Module):
    """YOLOv8-cls at scale ``n``, ``s`` or ``m``; ``forward`` returns logits ``(B, num_classes)``.

    Args:
        scale: ``"n"``, ``"s"`` or ``"m"``.
        num_classes: output classes (2 for mildew).
        in_channels: image channels.
        dropout: before the final linear layer.
    """

    def __init__(self, scale: str = "n", num_classes: int = 2, in_channels: int = 3, dropout: float = 0.0):
        super().__init__()
        if scale not in YOLO_SCALES:
            raise ValueError(f"unknown YOLO scale {scale!r}; valid scales: {sorted(YOLO_SCALES)}")
        depth, width, max_channels = YOLO_SCALES[scale]
        layers: list[nn.Module] = []
        channels = in_channels
        for kind, base, repeats in _BACKBONE:
            out = _divisible(min(base, max_channels) * width)
            if kind == "conv":
                layers.append(ConvBNSiLU(channels, out, 3, 2))
            else:
                layers.append(C2f(channels, out, max(round(repeats * depth), 1), shortcut=True))
            channels = out
        self.backbone = nn.Sequential(*layers)
        self.head = Classify(channels, num_classes, dropout=dropout)
        self.scale = scale
        self.num_classes = num_classes

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.backbone(x))

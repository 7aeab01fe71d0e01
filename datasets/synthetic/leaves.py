"""A procedural **synthetic** leaf set: healthy leaves and leaves with white powdery-mildew patches.

It exists so that ``train.py`` runs with no downloads; it is not a substitute for real photos. Each image is a
leaf-shaped green blade (serrated outline, midrib and side veins, shading, texture) on a soil / bench / foliage
background, sometimes with other leaves behind it and small specular highlights (hard negatives: glare is
white too). Positive leaves carry 1–8 powdery patches of varying size and density made of many tiny spore
dots. Images are blurred, noised and JPEG-compressed. Each leaf is rendered in ``views_per_leaf`` poses and
lights; its id is the ``group`` so that a split keeps all views of one leaf together.

Photos are not all square: each view takes one of ``aspects`` (width / height; ``image_size`` is the longer
side), and in a non-square view the leaf lies, with probability ``border_fraction``, along the long axis with
its powdery patches (or, on a healthy leaf, its middle) in the outer tenth of the frame — where a centre crop to
a square would cut them away. Healthy and diseased leaves are placed alike, so the position tells nothing.

Image ``i`` depends only on ``(seed, i)``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

__all__ = ["SyntheticLeafSpec", "render_leaf_image", "write_synthetic_leaves", "CLASS_FOLDERS"]

CLASS_FOLDERS = ("healthy", "powdery_mildew")
LEAF_GENERATOR_VERSION = 2


@dataclass(frozen=True)
class SyntheticLeafSpec:
    """How many images, how big, and how hard."""

    count: int = 1200
    image_size: int = 256
    positive_fraction: float = 1 / 6  # the reference thesis's frames: 1 133 of 6 817 with mildew
    views_per_leaf: int = 2
    min_patch_density: float = 0.35  # 0 makes some positives nearly invisible
    aspects: tuple[float, ...] = (1.0, 4 / 3, 16 / 9, 3 / 4)  # width / height, one drawn per view
    border_fraction: float = 0.5  # non-square views whose leaf (and patches) sit at a short edge
    seed: int = 0

    def __post_init__(self):
        if not self.aspects or any(not 0.2 <= a <= 5 for a in self.aspects):
            raise ValueError(f"aspects are width / height ratios in [0.2, 5], got {list(self.aspects)}")
        if not 0 <= self.border_fraction <= 1:
            raise ValueError(f"border_fraction is a probability in [0, 1], got {self.border_fraction!r}")


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale: int) -> np.ndarray:
    import cv2

    height, width = shape
    coarse = rng.random((max(2, height // scale), max(2, width // scale))).astype(np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)


def _background(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    kind = rng.integers(3)
    base = [
        np.array([110, 80, 55]),  # soil
        np.array([200, 200, 195]),  # bench / plastic
        np.array([40, 80, 35]),  # foliage
    ][kind] * rng.uniform(0.85, 1.15, 3)
    noise = _smooth_noise(rng, shape, rng.integers(8, 40))[..., None]
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]] / max(shape)
    gradient = (1 + rng.uniform(-0.3, 0.3) * (xx - 0.5) + rng.uniform(-0.3, 0.3) * (yy - 0.5))[..., None]
    return np.clip(base * gradient * (0.8 + 0.4 * noise), 0, 255).astype(np.float32)


@dataclass
class _Leaf:
    length: float
    width: float
    serration: float
    teeth: int
    tip: float
    color: np.ndarray
    vein_count: int
    patches: list  # (u, v, radius, density) in leaf coordinates, u along the midrib in [0, 1], v across in [-1, 1]


def _sample_leaf(rng: np.random.Generator, size: int, positive: bool, min_density: float) -> _Leaf:
    patches = []
    if positive:
        for _ in range(int(rng.integers(1, 9))):
            patches.append(
                (rng.uniform(0.1, 0.9), rng.uniform(-0.8, 0.8), rng.uniform(0.04, 0.22), rng.uniform(min_density, 1))
            )
    return _Leaf(
        length=rng.uniform(0.55, 0.85) * size,
        width=rng.uniform(0.25, 0.5),
        serration=rng.uniform(0.0, 0.05),
        teeth=int(rng.integers(12, 40)),
        tip=rng.uniform(0.6, 1.4),
        color=np.array([rng.uniform(35, 95), rng.uniform(100, 175), rng.uniform(25, 75)]),
        vein_count=int(rng.integers(4, 9)),
        patches=patches,
    )


def _outline(leaf: _Leaf, center, angle: float, samples: int = 80) -> tuple[np.ndarray, callable]:
    t = np.linspace(0, 1, samples)
    half = leaf.width * leaf.length * np.sin(np.pi * t**leaf.tip) ** 0.9 / 2
    half *= 1 + leaf.serration * np.abs(np.sin(np.pi * leaf.teeth * t))
    cos, sin = math.cos(angle), math.sin(angle)

    def to_image(u, v):
        """Leaf coordinates (u along the midrib in [0, 1], v in half-widths) → pixels."""
        along = (np.asarray(u) - 0.5) * leaf.length
        across = np.asarray(v)
        return center[0] + along * cos - across * sin, center[1] + along * sin + across * cos

    left = np.stack(to_image(t, half), -1)
    right = np.stack(to_image(t[::-1], -half[::-1]), -1)
    return np.concatenate([left, right]).astype(np.int32), to_image


def _draw_leaf(image, rng, leaf: _Leaf, center, angle: float, light) -> np.ndarray:
    import cv2

    shape = image.shape[:2]
    size = min(shape)
    polygon, to_image = _outline(leaf, center, angle)
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [polygon], 1)
    texture = 0.85 + 0.3 * _smooth_noise(rng, shape, int(rng.integers(4, 16)))
    blade = leaf.color[None, None, :] * (texture * light)[..., None]
    veins = np.zeros(shape, np.float32)
    points = np.stack(to_image(np.linspace(0.02, 0.98, 30), np.zeros(30)), -1).astype(np.int32)
    cv2.polylines(veins, [points], False, 1.0, thickness=max(1, size // 128))
    half_width = leaf.width * leaf.length / 2
    for k in range(leaf.vein_count):
        u0 = 0.12 + 0.76 * k / max(1, leaf.vein_count - 1)
        for side in (-1, 1):
            u = np.linspace(u0, min(0.98, u0 + 0.18), 8)
            v = side * np.linspace(0, 0.8, 8) * half_width * np.sin(np.pi * u0)
            cv2.polylines(veins, [np.stack(to_image(u, v), -1).astype(np.int32)], False, 0.7, thickness=1)
    veins = cv2.GaussianBlur(veins, (3, 3), 0)
    blade = blade * (1 + 0.35 * veins[..., None])
    if leaf.patches:
        powder = np.zeros(shape, np.float32)
        for u, v, radius, density in leaf.patches:
            cu, cv_ = to_image(u, v * half_width)
            r = radius * leaf.length
            dots = int(density * 60 * (r / 4) ** 2) + 20
            xs = rng.normal(cu, r / 2, dots)
            ys = rng.normal(cv_, r / 2, dots)
            inside = (xs >= 0) & (xs < shape[1]) & (ys >= 0) & (ys < shape[0])
            np.add.at(powder, (ys[inside].astype(int), xs[inside].astype(int)), density)
        powder = cv2.GaussianBlur(powder, (0, 0), max(0.6, max(shape) / 400))
        powder = np.clip(powder * 1.5, 0, 0.9)[..., None]
        blade = blade * (1 - powder) + rng.uniform(215, 250) * powder
    mask3 = cv2.GaussianBlur(mask.astype(np.float32), (3, 3), 0)[..., None]
    return image * (1 - mask3) + blade * mask3


def _border_pose(rng: np.random.Generator, leaf: _Leaf, shape: tuple[int, int]) -> tuple[np.ndarray, float]:
    """A landscape view's leaf centre and angle that put its patches' centroid (a healthy leaf's middle) in the
    outer tenth of a random side, the leaf along the long axis."""
    height, width = shape
    u_mean = float(np.mean([p[0] for p in leaf.patches])) if leaf.patches else 0.5
    side = rng.choice([-1.0, 1.0])
    angle = rng.uniform(-0.3, 0.3)
    if (u_mean - 0.5) * side < 0:  # point the patchy end of the midrib at the chosen side
        angle += math.pi
    target = rng.uniform(0.02, 0.1) * width
    target = target if side < 0 else width - target
    along = (u_mean - 0.5) * leaf.length
    centre = np.array([target - along * math.cos(angle), height / 2 + rng.uniform(-0.1, 0.1) * height])
    return centre, angle


def render_leaf_image(spec: SyntheticLeafSpec, index: int) -> tuple[np.ndarray, int, str]:
    """Image ``index`` of the set: ``(H, W, 3) uint8 RGB`` (the longer side ``spec.image_size``), label (1 =
    mildew) and group (leaf id)."""
    import cv2

    leaf_id = index // spec.views_per_leaf
    leaf_rng = np.random.default_rng(spec.seed * 1_000_003 + leaf_id)
    positive = bool(leaf_rng.random() < spec.positive_fraction)
    rng = np.random.default_rng([spec.seed, index, 7])  # the view: aspect, pose, light, background, camera
    aspect = float(spec.aspects[int(rng.integers(len(spec.aspects)))])
    portrait = aspect < 1
    long_side = spec.image_size
    short_side = max(8, round(long_side * min(aspect, 1 / aspect)))
    shape = (short_side, long_side)  # rendered landscape; a portrait view is its transpose
    leaf = _sample_leaf(leaf_rng, short_side, positive, spec.min_patch_density)
    image = _background(rng, shape)
    for _ in range(int(rng.integers(0, 3))):  # other, healthy leaves behind
        other = _sample_leaf(rng, short_side, False, 0.0)
        centre = rng.uniform(0, 1, 2) * (long_side, short_side)
        image = _draw_leaf(image, rng, other, centre, rng.uniform(0, 2 * math.pi), 0.7 + 0.2 * rng.random())
    yy, xx = np.mgrid[0:short_side, 0:long_side] / long_side
    light = 0.75 + 0.5 * (rng.uniform(-0.5, 0.5) * (xx - 0.5) + rng.uniform(-0.5, 0.5) * (yy - 0.5) + 0.5)
    if short_side != long_side and rng.random() < spec.border_fraction:
        centre, angle = _border_pose(rng, leaf, shape)
    else:
        centre = np.array([long_side, short_side]) / 2 + rng.uniform(-0.1, 0.1, 2) * short_side
        angle = rng.uniform(0, 2 * math.pi)
    image = _draw_leaf(image, rng, leaf, centre, angle, light)
    if rng.random() < 0.3:  # glare: small bright specular spots, on healthy leaves too
        for _ in range(int(rng.integers(1, 4))):
            cv2.circle(
                image,
                tuple(int(c) for c in rng.uniform(0.2, 0.8, 2) * (long_side, short_side)),
                int(rng.integers(1, 4)),
                (245, 245, 240),
                -1,
            )
    sigma = rng.uniform(0, 1.2)
    if sigma > 0.3:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    image = image + rng.normal(0, rng.uniform(0, 6), image.shape)
    image = np.clip(image, 0, 255).astype(np.uint8)
    if portrait:
        image = np.ascontiguousarray(image.transpose(1, 0, 2))
    quality = int(rng.integers(70, 96))
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    image = cv2.cvtColor(cv2.imdecode(encoded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return image, int(positive), f"leaf{leaf_id:05d}"


def write_synthetic_leaves(
    root: str | Path, spec: SyntheticLeafSpec = SyntheticLeafSpec(), progress: bool = True
) -> Path:
    """Write the set as ``root/{healthy,powdery_mildew}/*.jpg`` + ``labels.csv``; reused when already there.

    Returns the path of ``labels.csv``.
    """
    import cv2

    root = Path(root)
    stamp = root / "spec.json"
    meta = {"spec": asdict(spec), "version": LEAF_GENERATOR_VERSION}
    labels = root / "labels.csv"
    meta = json.loads(json.dumps(meta))  # tuples as the file holds them: lists
    if stamp.exists() and labels.exists() and json.loads(stamp.read_text()) == meta:
        return labels
    for folder in CLASS_FOLDERS:
        (root / folder).mkdir(parents=True, exist_ok=True)
        for old in (root / folder).glob("*.jpg"):
            old.unlink()
    rows = []
    for index in tqdm(range(spec.count), desc="synthetic leaves", unit="img", disable=not progress, leave=False):
        image, label, group = render_leaf_image(spec, index)
        relative = f"{CLASS_FOLDERS[label]}/{index:06d}.jpg"
        cv2.imwrite(str(root / relative), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        rows.append((relative, CLASS_FOLDERS[label], group))
    with labels.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "label", "group"])
        writer.writerows(rows)
    stamp.write_text(json.dumps(meta, indent=2))
    return labels

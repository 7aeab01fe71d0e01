"""A depth model of a time-of-flight (AMCW) RGB-D camera, the Azure Kinect / Orbbec Femto kind, one knob per effect.

An amplitude-modulated continuous-wave camera measures, for each pixel, the phase of the returned light: one range
for the pixel's whole footprint. What it gets wrong, from the published characterisations (Lange and Seitz,
*Solid-state time-of-flight range camera*, IEEE JQE 2001; Fürsattel et al., *A comparative error analysis of
current time-of-flight sensors*, IEEE TCI 2016; Tölgyessy et al., *Evaluation of the Azure Kinect and its comparison
to Kinect V1 and Kinect V2*, Sensors 2021; Microsoft's Azure Kinect DK hardware specification):

- ``sigma``, ``ambient`` — shot noise. The range error of a pixel of amplitude ``A`` under background light ``B``
  is σ ∝ √(A + B) / A (Lange and Seitz): ``sigma`` is σ for the reference return (reflectivity 0.5, head-on, 1 m,
  no ambient light) and ``ambient`` the background light in units of that return. Indoors (``ambient`` ≈ 0) σ grows
  as the range (A ∝ ρ cos θ / r²); in sunlight (``ambient`` ≫ A) as r² √B — outdoors the noise is several times
  the indoor one and varies with the hour [1.5 mm, 0];
- ``reflectivity`` — near-infrared reflectivity of each surface kind (fruit, leaf, stem, background); a dark
  surface returns less and is noisier, and its share of a mixed pixel is smaller [fruit 0.6, leaf 0.5, …];
- ``supersample`` — mixed ("flying") pixels: each pixel's footprint is sampled ``supersample`` × ``supersample``
  times and its range is the amplitude-weighted mean of the sub-samples' ranges (the first-order phasor sum of two
  returns), so a pixel straddling the fruit's edge reads a range between the fruit and what is behind it [3];
- ``multipath`` — light that reaches a surface after bouncing off a nearer one beside it arrives late: surfaces at
  the bottom of a concave pocket (a fruit behind leaves, the board beside a fruit) read farther. The indirect
  return's share is ``multipath`` × the fraction of the window (``multipath_window`` m) standing in front of the
  pixel, its extra path twice their mean depth offset — a first-order model, not a light-transport simulation
  [0.3, 0.04 m];
- ``min_amplitude`` — the SDK invalidates pixels whose return is too weak (a dark or far surface) [0.02 of the
  reference return];
- ``scale_error`` — one relative range error per frame (Microsoft specifies a systematic error below 11 mm +
  0.1 % of the distance) [0.2 %]; ``depth_unit`` — the 1 mm of the 16-bit depth image;
- ``register`` — depth registered to the colour image: each colour pixel takes the depth pixel under it (nearest),
  so a crop cut from a 1080p colour image has ``register`` ≈ 2.3 colour pixels per depth pixel on an Azure Kinect
  (colour focal 960 px, depth NFOV focal 417 px) and its mixed rim is that many pixels wide [1: the depth grid].

`ToF.scaled` multiplies every artefact's strength as `sensor.D435.scaled` does (0: ideal, 1: typical, 2: twice).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from greenhouse_vision.datasets.synthetic.raycast import BACKGROUND, FRUIT, LEAF, NEIGHBOUR, Camera
from greenhouse_vision.datasets.synthetic.sensor import MEASURED, MIXED, artefact_factors

__all__ = ["ToF", "TOF_ARTEFACTS", "AZURE_NFOV", "measure_tof", "register_nearest"]

# The Azure Kinect's narrow-field depth mode, unbinned: 640 × 576 pixels, 75° × 65°.
AZURE_NFOV = Camera(width=640, height=576, hfov_deg=75.0, vfov_deg=65.0)
STEM = 5  # realistic.STEM (kept here so that this module does not import the renderer)
_DEFAULT_REFLECTIVITY = {FRUIT: 0.6, NEIGHBOUR: 0.6, LEAF: 0.5, STEM: 0.35, BACKGROUND: 0.4}


@dataclass(frozen=True)
class ToF:
    """Knobs of the time-of-flight model (see the module's list); defaults are a typical camera indoors."""

    sigma: float = 0.0015
    ambient: float = 0.0
    reflectivity: dict = field(default_factory=lambda: dict(_DEFAULT_REFLECTIVITY))
    supersample: int = 3
    multipath: float = 0.3
    multipath_window: float = 0.04
    min_amplitude: float = 0.02
    scale_error: float = 0.002
    depth_unit: float = 0.001
    register: float = 1.0
    min_depth: float = 0.25

    def __post_init__(self):
        for name in ("sigma", "ambient", "multipath", "min_amplitude", "scale_error", "depth_unit"):
            if getattr(self, name) < 0:
                raise ValueError(f"ToF.{name} must be ≥ 0, got {getattr(self, name)}")
        if self.supersample < 1 or int(self.supersample) != self.supersample:
            raise ValueError(f"ToF.supersample must be an integer ≥ 1, got {self.supersample}")
        if self.register < 1:
            raise ValueError(f"ToF.register is colour pixels per depth pixel, ≥ 1, got {self.register}")
        if self.multipath_window <= 0 or self.min_depth <= 0:
            raise ValueError("ToF.multipath_window and ToF.min_depth must be > 0")
        unknown = sorted(set(self.reflectivity) - set(_DEFAULT_REFLECTIVITY))
        if unknown or not all(0 < v <= 1 for v in self.reflectivity.values()):
            raise ValueError(f"ToF.reflectivity maps surface labels to (0, 1], got {self.reflectivity}")

    def depth_rms(self, depth: float, reflectivity: float = 0.5) -> float:
        """The model's head-on range σ (m) at ``depth`` m for a surface of that reflectivity."""
        amplitude = reflectivity / 0.5 / depth**2
        return self.sigma * math.sqrt(amplitude + self.ambient) / amplitude

    def scaled(self, strength: float | None = None, **artefacts: float) -> ToF:
        """Every artefact × ``strength``, or the named artefacts (keys of `TOF_ARTEFACTS`) × their own factor."""
        changes: dict = {}
        for name, factor in artefact_factors(TOF_ARTEFACTS, strength, artefacts, "time-of-flight").items():
            if name == "mixed_pixels":
                changes["supersample"] = self.supersample if factor > 0 else 1
            else:
                for knob in TOF_ARTEFACTS[name]:
                    changes[knob] = getattr(self, knob) * factor
        return replace(self, **changes)


# Each artefact a study sweeps, and the knobs it scales (mixed pixels are on at any strength above 0).
TOF_ARTEFACTS = {
    "depth_noise": ("sigma",),
    "ambient": ("ambient",),
    "mixed_pixels": ("supersample",),
    "multipath": ("multipath",),
    "calibration": ("scale_error",),
}
assert all(k in {f.name for f in fields(ToF)} for knobs in TOF_ARTEFACTS.values() for k in knobs)


def measure_tof(
    range_fine: np.ndarray,
    label_fine: np.ndarray,
    cos_fine: np.ndarray,
    ray_norm: np.ndarray,
    sensor: ToF,
    focal_px: float,
    rng: np.random.Generator,
    reflectivity: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the camera reports for a scene rendered ``s`` × ``s`` times finer than its pixels (``s`` =
    ``sensor.supersample``).

    Args:
        range_fine: ``(H·s, W·s)`` range along each sub-sample's ray, metres; inf where it meets nothing.
        label_fine: ``(H·s, W·s)`` the surface each sub-sample meets (raycast labels; -1: nothing).
        cos_fine: ``(H·s, W·s)`` |cos| of the incidence.
        ray_norm: ``(H, W)`` the length of each pixel's z = 1 ray (range = z × it).
        focal_px: the depth camera's focal length in pixels.
        reflectivity: surface label → reflectivity for this frame (default: ``sensor.reflectivity``).

    Returns:
        ``(H, W)`` z in metres (nan: no depth), ``(H, W)`` codes (`MEASURED`, `MIXED`) and ``(H, W)`` the label that
        returned most of each pixel's light.
    """
    s = sensor.supersample
    h, w = ray_norm.shape
    if range_fine.shape != (h * s, w * s):
        raise ValueError(f"range_fine must be {(h * s, w * s)} for {(h, w)} pixels at supersample {s}")
    reflect = reflectivity or sensor.reflectivity
    rho = np.zeros(label_fine.shape)
    for label, value in reflect.items():
        rho[label_fine == label] = value
    hit = np.isfinite(range_fine)
    r = np.where(hit, range_fine, 1.0)
    amplitude = np.where(hit, rho / 0.5 * np.clip(cos_fine, 0.05, 1.0) / r**2, 0.0)  # 1: the reference return

    def blocks(image: np.ndarray) -> np.ndarray:
        return image.reshape(h, s, w, s).transpose(0, 2, 1, 3).reshape(h, w, s * s)

    amp, ranges, lab = blocks(amplitude), blocks(np.where(hit, range_fine, 0.0)), blocks(label_fine)
    pixel_amp = amp.mean(-1)
    total = amp.sum(-1)
    safe = np.where(total > 0, total, 1.0)
    measured = (amp * ranges).sum(-1) / safe
    # the label that returned most of the light, and whether the footprint mixed two surfaces
    share = np.zeros((h, w))
    dominant = np.full((h, w), -1, dtype=label_fine.dtype)
    for label in np.unique(label_fine[hit]):
        part = np.where(lab == label, amp, 0.0).sum(-1) / safe
        better = part > share
        share, dominant = np.where(better, part, share), np.where(better, label, dominant)
    spread = np.where(amp > 0, ranges, -np.inf).max(-1) - np.where(amp > 0, ranges, np.inf).min(-1)
    code = np.where((share < 0.95) & (spread > 0.01), MIXED, MEASURED).astype(np.int8)

    if sensor.multipath > 0:  # late light from nearer surfaces beside the pixel (a concave pocket)
        valid = total > 0
        radius = max(1, round(sensor.multipath_window * focal_px / max(float(np.median(measured[valid])), 0.1)))
        window = sensor.multipath_window
        offset = np.zeros((h, w))
        front = np.zeros((h, w))
        padded = np.pad(np.where(valid, measured, np.inf), radius, constant_values=np.inf)
        steps = range(-radius, radius + 1, max(1, radius // 3))  # a sparse lattice over the window
        for dv in steps:
            for du in steps:
                other = padded[radius + dv : radius + dv + h, radius + du : radius + du + w]
                gap = np.where(np.isfinite(other), measured - other, 0.0)
                near = (gap > 0.005) & (gap < window)
                front += near
                offset += np.where(near, gap, 0.0)
        indirect = sensor.multipath * front / len(steps) ** 2
        extra = 2 * offset / np.maximum(front, 1)
        measured = np.where(valid, measured + indirect / (1 + indirect) * extra, measured)

    noise = sensor.sigma * np.sqrt(pixel_amp + sensor.ambient) / np.where(pixel_amp > 0, pixel_amp, 1.0)
    measured = measured + rng.standard_normal((h, w)) * noise
    if sensor.scale_error > 0:
        measured = measured * (1 + rng.normal(0, sensor.scale_error))
    z = measured / ray_norm
    if sensor.depth_unit > 0:
        z = np.round(z / sensor.depth_unit) * sensor.depth_unit
    invalid = (total <= 0) | (pixel_amp < sensor.min_amplitude) | (z < sensor.min_depth)
    return np.where(invalid, np.nan, z), code, np.where(total > 0, dominant, -1)


def register_nearest(shape: tuple[int, int], factor: float, origin: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Depth registered to a colour grid ``factor`` times finer (a camera at the same centre, focal × ``factor``):
    colour pixel ``k`` looks along the ray of depth coordinate ``k / factor`` and takes the depth pixel nearest it.
    For a depth region of ``shape`` (h, w) whose first pixel is ``origin`` (u, v), returns the index maps ``rows``,
    ``cols`` into the region and the colour pixels' own indices ``(us, vs)``."""
    h, w = shape
    us = np.arange(math.ceil((origin[0] - 0.5) * factor), math.floor((origin[0] + w - 0.5) * factor) + 1)
    vs = np.arange(math.ceil((origin[1] - 0.5) * factor), math.floor((origin[1] + h - 0.5) * factor) + 1)
    cols = np.clip(np.floor(us / factor + 0.5).astype(int) - origin[0], 0, w - 1)  # halves round up, not to even
    rows = np.clip(np.floor(vs / factor + 0.5).astype(int) - origin[1], 0, h - 1)
    return rows, cols, us, vs

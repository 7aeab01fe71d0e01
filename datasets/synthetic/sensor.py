"""A depth model of the Intel RealSense D435/D435i stereo camera, one documented knob per effect.

The camera triangulates a projected-pattern stereo pair with baseline ``B`` (50 mm on the D435) and reports depth
in the left imager's frame. Its public characterisation (Grunnet-Jepsen, Sweetser, Woodfill: *Best-Known-Methods
for Tuning Intel RealSense D400 Depth Cameras for Best Performance*, and *Depth Post-Processing for Intel
RealSense D400 Depth Cameras*; Intel, 2018–2019) gives what each knob models:

Knobs (typical value in brackets; docs/methods/sensor.md has the sources and the reasoning):

- ``subpixel`` — RMS disparity error, px: depth RMS = z² · subpixel / (f · B), so it grows as z² and with a
  smaller f (a lower resolution) [0.08; Intel quotes 0.05–0.1 on textured, well-lit scenes];
- ``tail_fraction``, ``tail_scale``, ``tail_far`` — a heavy, asymmetric tail: that share of pixels gets an error
  ``tail_scale`` × larger, most of them beyond the surface (pattern light scattered under the skin, mismatches)
  [3 %, 6×, 70 % far];
- ``disparity_step``, ``depth_unit`` — quantisation: disparity in 1/32 px (librealsense's DISPARITY32 frames),
  Z16 depth in 1 mm units [1/32 px, 1 mm];
- ``flying`` — mixed ("flying") pixels: a matching window that straddles a depth edge returns a disparity between
  the two surfaces; the probability for a pixel next to an edge [0.5];
- ``skin_holes``, ``hole_size`` — low fill on dark or specular skin: correlated holes covering that share of fruit
  pixels, blobs of about ``hole_size`` px [5 %, 4 px]; ``specular`` — probability of a specular highlight (no
  depth) where the skin faces the camera [0.3];
- ``grazing``, ``grazing_law`` — error and loss at grazing incidence: the error grows as σ × (1 + grazing ·
  (1/cos θ − 1)) (``"secant"``, an assumption) or as σ × (1 + grazing · 0.087 · θ² / (π/2 − θ)²) (``"nguyen"``: the
  shape Nguyen, Izadi and Lovell measured on a Kinect, flat to about 60° and steep beyond, with its angle term
  over its axial term at 0.7 m), capped at 8×; beyond 70° a growing share of pixels returns nothing, all of them
  by 88° [1, secant];
- ``shadow`` — the occlusion band: background just left of a nearer object, unseen by the right imager [on];
- ``dropout``, ``speckle`` — isolated invalid pixels; isolated wrong matches at a random disparity [1 %, 0.5 %];
- ``scale_error`` — a calibration error: one relative depth error for the whole frame, drawn N(0, scale_error),
  which scales every coordinate of a crop (x, y ∝ z) and so its volume by about (1 + e)³ [0.5 %; Intel specifies
  absolute accuracy within 2 % at 2 m];
- ``spatial``, ``temporal``, ``hole_filling`` — librealsense post-processing that users often leave on: the
  edge-preserving spatial filter (α 0.5, δ 20, 2 iterations), the temporal filter (α 0.4, δ 20, 4 frames) and
  hole filling ("farthest from around") [off].

`D435.scaled` multiplies every artefact's strength (0: an ideal sensor, 1: typical, 2: twice typical) or one
artefact's (``D435().scaled(flying=2)``), which is how the robustness study sweeps them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from statistics import NormalDist

import numpy as np

__all__ = [
    "D435",
    "ARTEFACTS",
    "artefact_factors",
    "GRAZING_LAWS",
    "grazing_factor",
    "measure_depth",
    "MEASURED",
    "MIXED",
    "SPECKLE",
]

# What `measure_depth` did to each returned pixel.
MEASURED, MIXED, SPECKLE = 0, 1, 2


# How the depth error grows with the incidence θ (`D435.grazing_law`).
GRAZING_LAWS = ("secant", "nguyen")
# Nguyen, Izadi, Lovell 2012 (Kinect): σ_z = 1.2 mm + 1.9 mm·(z − 0.4)² + (0.1 mm/√z)·θ²/(π/2 − θ)²; the angle term's
# coefficient over the axial term at 0.7 m, the middle of a greenhouse robot's range.
NGUYEN_ANGLE = 0.0001 / math.sqrt(0.7) / (0.0012 + 0.0019 * (0.7 - 0.4) ** 2)


def grazing_factor(cos_incidence: np.ndarray, grazing: float, law: str = "secant") -> np.ndarray:
    """How many times the head-on depth error a pixel at incidence θ gets (≥ 1, capped at 8)."""
    cos = np.clip(cos_incidence, 0.05, 1.0)
    if law == "secant":
        growth = 1 / cos - 1
    elif law == "nguyen":
        theta = np.arccos(cos)
        growth = NGUYEN_ANGLE * theta**2 / (math.pi / 2 - theta) ** 2
    else:
        raise ValueError(f"grazing law must be one of {GRAZING_LAWS}, got {law!r}")
    return np.minimum(1 + grazing * growth, 8.0)


# Knobs that are probabilities: checked to lie in [0, 1], and capped at 1 when scaled.
_PROBABILITIES = ("tail_fraction", "tail_far", "flying", "skin_holes", "specular", "dropout", "speckle", "shadow")


@dataclass(frozen=True)
class D435:
    """Knobs of the D435 depth model (see the module's table); defaults are the typical camera at 848×480."""

    baseline: float = 0.050
    subpixel: float = 0.08
    tail_fraction: float = 0.03
    tail_scale: float = 6.0
    tail_far: float = 0.7
    disparity_step: float = 1 / 32
    depth_unit: float = 0.001
    flying: float = 0.5
    edge_jump: float = 0.02
    skin_holes: float = 0.05
    hole_size: float = 4.0
    specular: float = 0.3
    grazing: float = 1.0
    grazing_law: str = "secant"
    shadow: float = 1.0
    dropout: float = 0.01
    speckle: float = 0.005
    scale_error: float = 0.005
    spatial: bool = False
    temporal: bool = False
    hole_filling: bool = False
    min_depth: float = 0.17

    def __post_init__(self):
        for name in ("baseline", "tail_scale", "hole_size", "min_depth"):
            if getattr(self, name) <= 0:
                raise ValueError(f"D435.{name} must be > 0, got {getattr(self, name)}")
        for name in _PROBABILITIES:
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"D435.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.grazing_law not in GRAZING_LAWS:
            raise ValueError(f"D435.grazing_law must be one of {GRAZING_LAWS}, got {self.grazing_law!r}")
        for name in ("subpixel", "disparity_step", "depth_unit", "grazing", "edge_jump", "scale_error"):
            if getattr(self, name) < 0:
                raise ValueError(f"D435.{name} must be ≥ 0, got {getattr(self, name)}")

    def depth_rms(self, depth: float, focal_px: float) -> float:
        """The model's Gaussian depth RMS at ``depth`` metres for a focal length in pixels (z² · subpixel / fB)."""
        return depth**2 * self.subpixel / (focal_px * self.baseline)

    def scaled(self, strength: float | None = None, **artefacts: float) -> D435:
        """Every artefact × ``strength``, or the named artefacts (keys of `ARTEFACTS`) × their own factor."""
        changes: dict = {}
        for name, factor in artefact_factors(ARTEFACTS, strength, artefacts, "sensor").items():
            for knob in ARTEFACTS[name]:
                value = getattr(self, knob)
                if isinstance(value, bool):
                    changes[knob] = factor >= 1  # an on/off filter: on from "typical" up
                elif knob in _PROBABILITIES:
                    changes[knob] = min(1.0, value * factor)
                else:
                    changes[knob] = value * factor
        return replace(self, **changes)


# Each artefact the robustness study sweeps, and the knobs it scales.
ARTEFACTS = {
    "depth_noise": ("subpixel",),
    "tails": ("tail_fraction",),
    "quantisation": ("disparity_step", "depth_unit"),
    "flying_pixels": ("flying",),
    "holes": ("skin_holes", "specular"),
    "grazing": ("grazing",),
    "shadow": ("shadow",),
    "speckle": ("dropout", "speckle"),
    "calibration": ("scale_error",),
    "post_processing": ("spatial", "temporal", "hole_filling"),
}
assert all(k in {f.name for f in fields(D435)} for knobs in ARTEFACTS.values() for k in knobs)


def artefact_factors(table: dict, strength: float | None, artefacts: dict, kind: str) -> dict[str, float]:
    """``{artefact: factor}`` for a camera model's ``scaled``: every key of ``table`` at ``strength`` (when given),
    then the named ``artefacts``; unknown names and negative factors raise ValueError (``kind`` names the model)."""
    if strength is not None:
        artefacts = {name: strength for name in table} | artefacts
    unknown = sorted(set(artefacts) - set(table))
    if unknown:
        raise ValueError(f"unknown {kind} artefacts {unknown}; valid: {sorted(table)}")
    for name, factor in artefacts.items():
        if factor < 0:
            raise ValueError(f"artefact strength must be ≥ 0, got {name}={factor}")
    return artefacts


def _gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    radius = max(1, int(3 * sigma))
    x = np.arange(-radius, radius + 1)
    kernel = np.exp(-(x**2) / (2 * sigma**2))
    kernel /= kernel.sum()
    padded = np.pad(image, radius, mode="reflect")
    rows = np.apply_along_axis(lambda r: np.convolve(r, kernel, mode="valid"), 1, padded)
    return np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="valid"), 0, rows)


def _neighbour_extremes(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least and largest finite depth among each pixel's 8 neighbours (inf / -inf where none)."""
    padded = np.pad(depth, 1, constant_values=np.inf)
    finite = np.isfinite(padded)
    low = np.full(depth.shape, np.inf)
    high = np.full(depth.shape, -np.inf)
    h, w = depth.shape
    for dv in (0, 1, 2):
        for du in (0, 1, 2):
            if dv == du == 1:
                continue
            window = padded[dv : dv + h, du : du + w]
            ok = finite[dv : dv + h, du : du + w]
            low = np.where(ok, np.minimum(low, window), low)
            high = np.where(ok, np.maximum(high, window), high)
    return low, high


def occlusion_shadow(disparity: np.ndarray) -> np.ndarray:
    """Pixels the right imager cannot see: some nearer pixel to their right lands on the same right-image column.

    A pixel ``u`` with disparity ``d`` maps to ``u − d`` in the right image; it is hidden when a pixel ``u' > u``
    has ``u' − d(u') ≤ u − d(u)`` — i.e. ``max_{u' > u} (d(u') − u') > d(u) − u`` (0 disparity: no surface).
    """
    h, w = disparity.shape
    columns = np.arange(w)
    shifted = disparity - columns
    right_max = np.maximum.accumulate(shifted[:, ::-1], axis=1)[:, ::-1]
    beyond = np.full((h, w), -np.inf)
    beyond[:, :-1] = right_max[:, 1:]
    return (disparity > 0) & (beyond > shifted + 0.5)


def _domain_transform(disparity: np.ndarray, alpha: float, delta: float, iterations: int) -> np.ndarray:
    """librealsense's spatial filter: recursive exponential smoothing along rows and columns, both directions,
    that stops at steps larger than ``delta`` (pixels of disparity) and at holes."""
    out = disparity.copy()
    for _ in range(iterations):
        for axis in (1, 0):
            view = out if axis == 1 else out.T
            for order in (range(1, view.shape[1]), range(view.shape[1] - 2, -1, -1)):
                for j in order:
                    previous = view[:, j - 1] if order.step == 1 else view[:, j + 1]
                    current = view[:, j]
                    smooth = (current > 0) & (previous > 0) & (np.abs(current - previous) < delta)
                    view[:, j] = np.where(smooth, alpha * current + (1 - alpha) * previous, current)
    return out


def _fill_farthest(disparity: np.ndarray) -> np.ndarray:
    """librealsense's hole filling, mode "farthest from around": a hole takes the smallest disparity (the farthest
    depth) of its already-filled left and upper neighbours, in raster order."""
    out = disparity.copy()
    for v, u in zip(*np.nonzero(out <= 0)):  # row-major: raster order
        candidates = [out[v, u - 1]] if u > 0 and out[v, u - 1] > 0 else []
        if v > 0 and out[v - 1, u] > 0:
            candidates.append(out[v - 1, u])
        if candidates:
            out[v, u] = min(candidates)
    return out


def _noise(shape, sensor: D435, rng: np.random.Generator) -> np.ndarray:
    """Disparity errors in units of ``subpixel``: Gaussian with an asymmetric heavy tail (negative: farther)."""
    eps = rng.standard_normal(shape)
    if sensor.tail_fraction > 0:
        tail = rng.random(shape) < sensor.tail_fraction
        far = rng.random(shape) < sensor.tail_far
        magnitude = np.abs(rng.standard_normal(shape)) * sensor.tail_scale
        eps = np.where(tail, np.where(far, -magnitude, magnitude), eps)
    return eps


def measure_depth(
    depth: np.ndarray,
    skin: np.ndarray,
    cos_incidence: np.ndarray,
    sensor: D435,
    focal_px: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """What the D435 reports for a clean depth image.

    Args:
        depth: ``(H, W)`` true z per pixel, metres; inf where the ray meets nothing.
        skin: ``(H, W)`` bool, fruit skin (where dark or specular holes can appear).
        cos_incidence: ``(H, W)`` cosine between the pixel's ray and the surface normal.
        focal_px: the depth stream's horizontal focal length in pixels.

    Returns:
        measured ``(H, W)`` depth in metres (nan: no depth) and ``(H, W)`` codes (`MEASURED`, `MIXED`, `SPECKLE`).
    """
    fb = focal_px * sensor.baseline
    valid = np.isfinite(depth)
    disparity = np.where(valid, fb / np.where(valid, depth, 1.0), 0.0)
    code = np.full(depth.shape, MEASURED, dtype=np.int8)
    invalid = ~valid
    if sensor.shadow > 0:
        invalid |= occlusion_shadow(disparity) & (rng.random(depth.shape) < sensor.shadow)

    if sensor.flying > 0:
        low, high = _neighbour_extremes(np.where(valid, depth, np.inf))
        finite_depth = np.where(valid, depth, 0.0)
        far_edge = valid & np.isfinite(low) & (high - finite_depth > sensor.edge_jump)
        near_edge = valid & np.isfinite(low) & (finite_depth - low > sensor.edge_jump)
        other = np.where(near_edge, low, high)  # the other surface the window straddles
        mixed = (far_edge | near_edge) & (rng.random(depth.shape) < sensor.flying)
        weight = rng.random(depth.shape)
        other_disparity = fb / np.where(mixed, other, 1.0)
        disparity = np.where(mixed, (1 - weight) * disparity + weight * other_disparity, disparity)
        code[mixed] = MIXED

    sigma = sensor.subpixel * grazing_factor(cos_incidence, sensor.grazing, sensor.grazing_law)
    frames = 4 if sensor.temporal else 1
    measured = None
    for _ in range(frames):
        frame = disparity + sigma * _noise(depth.shape, sensor, rng)
        if measured is None:
            measured = frame
        else:  # librealsense's temporal filter: exponential average while the change stays below δ
            close = np.abs(frame - measured) < 20 / 32
            measured = np.where(close, 0.4 * frame + 0.6 * measured, frame)
    if sensor.speckle > 0:
        wrong = valid & (rng.random(depth.shape) < sensor.speckle)
        measured = np.where(wrong, disparity * rng.uniform(0.6, 1.6, depth.shape), measured)
        code[wrong] = SPECKLE

    if sensor.skin_holes > 0 and skin.any():
        field = _gaussian_blur(rng.standard_normal(depth.shape), sensor.hole_size / 2)
        field /= field.std() + 1e-12
        threshold = NormalDist().inv_cdf(1 - min(sensor.skin_holes, 1 - 1e-9))
        invalid |= skin & (field > threshold)
    if sensor.specular > 0 and skin.any() and rng.random() < sensor.specular:
        facing = np.where(skin, cos_incidence, -1.0)
        v, u = np.unravel_index(int(np.argmax(facing)), depth.shape)
        radius = rng.uniform(0.08, 0.2) * math.sqrt(skin.sum() / math.pi)
        rows, cols = np.ogrid[: depth.shape[0], : depth.shape[1]]
        invalid |= skin & ((rows - v) ** 2 + (cols - u) ** 2 <= radius**2)
    if sensor.grazing > 0:
        # no loss up to 70°, all pixels lost by 88° (cos 0.342 → 0.035), at strength 1
        loss = np.clip((0.342 - cos_incidence) / 0.307, 0, 1) * min(1.0, sensor.grazing)
        invalid |= rng.random(depth.shape) < loss
    if sensor.dropout > 0:
        invalid |= rng.random(depth.shape) < sensor.dropout

    if sensor.scale_error > 0:  # the frame's calibration error: every depth × (1 + e)
        measured = measured / (1 + rng.normal(0, sensor.scale_error))
    if sensor.disparity_step > 0:
        measured = np.round(measured / sensor.disparity_step) * sensor.disparity_step
    measured = np.where(invalid | (measured <= 0), 0.0, measured)
    if sensor.spatial:
        measured = _domain_transform(measured, alpha=0.5, delta=20 / 32, iterations=2)
    if sensor.hole_filling:
        measured = _fill_farthest(measured)
    z = np.where(measured > 0, fb / np.where(measured > 0, measured, 1.0), np.nan)
    if sensor.depth_unit > 0:
        z = np.round(z / sensor.depth_unit) * sensor.depth_unit
    z = np.where(z >= sensor.min_depth, z, np.nan)
    return z, code

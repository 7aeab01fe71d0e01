"""Where a crop lies against the crops a calibration (or a training run) was made on: its domain (numpy only).

A method is only known where it was measured. `crop_domain` reads four physical numbers off a crop, whatever the
method: ``distance_m`` (its median depth), ``points`` (its valid point count: density at that distance),
``noise_mm`` (its local depth roughness: the RMS of each point's and its nearest rays' depths about their plane,
on a subset, ≈ the camera's depth noise on a smooth fruit) and ``extent_mm`` (its larger lateral 5–95 % range: a crop
much wider than any fruit holds background). A calibration records the range of each over its crops
(`domain_ranges`, the 0.5–99.5 % quantiles); `assess` then says, for a new crop, which of them lie outside and by
how much, and the factor its interval widens by: per feature ``(x / high)^p`` above the range or ``(low / x)^p``
below it, multiplied, with ``p`` from how the error grows with it — 2 for distance (a stereo camera's depth noise
grows as z²), 1 for noise and extent (the error grows with the noise, and with the background share), ½ for
the point count below its range (an average over N points: σ ∝ 1/√N; more points than calibrated are flagged
but do not widen).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["DOMAIN_FEATURES", "MAX_WIDEN", "POWERS", "assess", "crop_domain", "domain_ranges", "merge_ranges"]

DOMAIN_FEATURES = ("distance_m", "points", "noise_mm", "extent_mm")
POWERS = {"distance_m": 2.0, "points": 0.5, "noise_mm": 1.0, "extent_mm": 1.0}
MAX_WIDEN = 20.0  # an interval 20× wider says "unknown" already; beyond, only the reasons grow
_UNITS = {"distance_m": ("distance", "m", 1.0, 2), "points": ("points", "", 1.0, 0),
          "noise_mm": ("depth noise", "mm", 1.0, 1), "extent_mm": ("extent", "mm", 1.0, 0)}  # fmt: skip
_SUBSET = 200
_NEIGHBOURS = 10
_MIN_NOISE_POINTS = 5 * _NEIGHBOURS  # fewer, and the "neighbourhoods" are the whole crop: its shape, not its noise


def crop_domain(points: np.ndarray) -> dict[str, float]:
    """The crop's ``distance_m``, ``points``, ``noise_mm`` and ``extent_mm`` (see the module docstring); NaN
    where undefined (fewer than 50 finite points for the noise)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(1)]
    nan = float("nan")
    if not len(points):
        return {"distance_m": nan, "points": 0.0, "noise_mm": nan, "extent_mm": nan}
    low, high = np.percentile(points[:, :2], [5, 95], axis=0)
    return {
        "distance_m": float(np.median(points[:, 2])),
        "points": float(len(points)),
        "noise_mm": _roughness(points) * 1000.0,
        "extent_mm": float((high - low).max()) * 1000.0,
    }


def _roughness(points: np.ndarray) -> float:
    """Median over an even subset of points of the RMS residual of each one's and its ``_NEIGHBOURS`` nearest
    rays' depth (nearest in x/z, y/z: a depth error moves a point along its ray, so neighbours by depth would hide
    it) about the plane z = a + b·x/z + c·y/z fitted to them, × √(k/(k−3)) for the plane's three parameters."""
    if len(points) < _MIN_NOISE_POINTS or (points[:, 2] <= 0).any():  # a handful of points: their plane, no noise
        return float("nan")
    angles = points[:, :2] / points[:, 2:3]
    subset = np.arange(0, len(points), max(1, len(points) // _SUBSET))[:_SUBSET]
    a = angles[subset]
    distances = (a**2).sum(1)[:, None] + (angles**2).sum(1)[None, :] - 2.0 * a @ angles.T  # (S, N)
    nearest = np.argpartition(distances, _NEIGHBOURS, axis=1)[:, : _NEIGHBOURS + 1]
    design = np.concatenate([np.ones(nearest.shape + (1,)), angles[nearest]], -1)  # (S, k + 1, 3)
    depth = points[nearest, 2]
    normal = np.einsum("ski,skj->sij", design, design) + 1e-12 * np.eye(3)
    coefficients = np.linalg.solve(normal, np.einsum("ski,sk->si", design, depth)[..., None])[..., 0]
    residual = depth - np.einsum("ski,si->sk", design, coefficients)
    count = nearest.shape[1]
    rms = np.sqrt((residual**2).mean(1)) * math.sqrt(count / (count - 3))
    return float(np.median(rms))


def domain_ranges(domains: Sequence[Mapping[str, float]], quantiles=(0.005, 0.995)) -> dict[str, list[float]]:
    """``{feature: [low, high]}``: each domain feature's quantiles over ``domains`` (finite values only; a feature
    with fewer than 10 is left out)."""
    out = {}
    for name in DOMAIN_FEATURES:
        values = np.array([d.get(name, math.nan) for d in domains], dtype=np.float64)
        values = values[np.isfinite(values)]
        if len(values) >= 10:
            out[name] = [float(v) for v in np.quantile(values, quantiles)]
    return out


def merge_ranges(first: Mapping[str, Sequence[float]], second: Mapping[str, Sequence[float]]) -> dict:
    """The union of two domains' ranges (a calibration updated on new crops knows both)."""
    out = {k: list(v) for k, v in first.items()}
    for name, (low, high) in second.items():
        if name in out:
            out[name] = [min(out[name][0], low), max(out[name][1], high)]
        else:
            out[name] = [low, high]
    return out


def assess(domain: Mapping[str, float], ranges: Mapping[str, Sequence[float]]) -> tuple[float, list[str]]:
    """``(widen, reasons)`` for one crop: the factor its interval widens by (1 inside every range, at most
    `MAX_WIDEN`) and one sentence per feature outside its range."""
    widen, reasons = 1.0, []
    for name, (low, high) in ranges.items():
        value = domain.get(name)
        if value is None or not math.isfinite(value) or low <= value <= high or low <= 0:
            continue
        ratio = value / high if value > high else low / max(value, 1e-12)
        if not (name == "points" and value > high):  # more points than calibrated: unknown, but not less information
            widen *= ratio ** POWERS.get(name, 1.0)
        label, unit, scale, digits = _UNITS.get(name, (name, "", 1.0, 2))
        where = "above" if value > high else "below"
        reasons.append(
            f"{label} {value * scale:.{digits}f}{' ' + unit if unit else ''} {where} the calibrated "
            f"{low * scale:.{digits}f}–{high * scale:.{digits}f}{' ' + unit if unit else ''}"
        )
    return min(widen, MAX_WIDEN), reasons

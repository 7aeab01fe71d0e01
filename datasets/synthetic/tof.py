"""One fruit as a time-of-flight camera sees it before a background: mixed pixels at its edge, a generous mask.

A time-of-flight pixel returns one range for its whole footprint: where the footprint straddles the fruit's edge
it mixes the fruit's return and the background's, weighted by their amplitudes (the share of the footprint each
covers over its range squared, one reflectivity), so its range lies between the two — the "mixed" or "flying"
pixels of the ToF literature. Each view here is one ellipsoid (random orientation) with its centre at ``distance``
on the optical axis's neighbourhood, each pixel's footprint sampled ``supersample`` × ``supersample``, a background
plane ``back`` metres behind the fruit's centre, an instance mask of every pixel the fruit touches grown by
``generous`` pixels (a hand-drawn mask), and Gaussian range noise of σ = ``sigma`` × the depth (shot noise that
sunlight raises). A model of the sensor's edge, not of a particular camera: numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TofView", "tof_view"]


@dataclass
class TofView:
    """``points (N, 3)`` metres (camera frame), ``pixels (N, 2)`` their (u, v) about the principal point,
    ``coverage (N,)`` the share of each pixel's footprint on the fruit (0: background, 1: fruit, between: mixed),
    ``volume`` m³ and the fruit's ``center``, ``semiaxes``, ``rotation``."""

    points: np.ndarray
    pixels: np.ndarray
    coverage: np.ndarray
    volume: float
    center: np.ndarray
    semiaxes: np.ndarray
    rotation: np.ndarray


def tof_view(
    rng: np.random.Generator,
    semiaxes,
    distance: float,
    focal: float = 600.0,
    sigma: float = 0.0015,
    back: float = 0.25,
    generous: int = 2,
    supersample: int = 4,
) -> TofView:
    """One view of an ellipsoid of ``semiaxes`` (metres) at ``distance`` m (see the module's docstring)."""
    semiaxes = np.asarray(semiaxes, dtype=np.float64)
    center = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), distance])
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    inverse = rotation @ np.diag(semiaxes**-2) @ rotation.T
    half = int(semiaxes.max() / distance * focal) + generous + 3
    cu, cv = (int(center[k] / center[2] * focal) for k in (0, 1))
    uu, vv = np.meshgrid(np.arange(cu - half, cu + half + 1), np.arange(cv - half, cv + half + 1))
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    ou, ov = np.meshgrid(offsets, offsets)
    rays = np.stack(
        [(uu.ravel()[:, None] + ou.ravel()) / focal, (vv.ravel()[:, None] + ov.ravel()) / focal,
         np.ones((uu.size, ou.size))], -1)  # fmt: skip
    a = np.einsum("psi,ij,psj->ps", rays, inverse, rays)
    b = -2 * np.einsum("psi,ij,j->ps", rays, inverse, center)
    disc = b * b - 4 * a * (center @ inverse @ center - 1)
    hit = disc > 0
    fruit = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0).sum(1) / np.maximum(hit.sum(1), 1)
    coverage = hit.mean(1)
    far = distance + back
    weight_fruit = coverage / np.where(coverage > 0, fruit, 1.0) ** 2
    weight_back = (1 - coverage) / far**2
    depth = (weight_fruit * fruit + weight_back * far) / (weight_fruit + weight_back)
    mask = (coverage > 0).reshape(uu.shape)
    for _ in range(generous):
        grown = mask.copy()
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        mask = grown
    mask = mask.ravel()
    measured = depth[mask] + rng.normal(0, sigma * depth[mask], int(mask.sum()))
    pixels = np.stack([uu.ravel()[mask], vv.ravel()[mask]], 1)
    points = np.column_stack([pixels / focal, np.ones(len(pixels))]) * measured[:, None]
    volume = 4 / 3 * math.pi * float(np.prod(semiaxes))
    return TofView(points, pixels.astype(np.int32), coverage[mask], volume, center, semiaxes, rotation)

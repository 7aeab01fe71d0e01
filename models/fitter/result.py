"""One crop's fit, why it failed, and the crop's seed."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from greenhouse_vision.models.fitter.algebra import oriented, quadric_volume

# why nothing was found, by status code
FIT_STATUS = (
    "found",
    "too few valid points",
    "no ellipsoid passes the shape and size filters",
    "the best ellipsoid explains too little of the fruit's points",
)
STATUS_FOUND, STATUS_TOO_FEW, STATUS_NO_ELLIPSOID, STATUS_UNEXPLAINED = range(len(FIT_STATUS))


@dataclass
class Fit:
    """One crop's fit, (one row of `models.ellipsoid.EllipsoidFit`): metres and m³, NaN where not found;
    ``inliers`` over the crop's points (``(N,)``), ``status`` one of the ``STATUS_*`` codes; ``num_dropped_points``
    non-finite rows, ``num_edge_points`` those the flying-pixel filter dropped (`FitterSettings.edges`)."""

    found: bool
    volume: float
    center: np.ndarray
    semiaxes: np.ndarray
    rotation: np.ndarray
    inliers: np.ndarray
    status: int
    num_hypotheses: int = 0
    num_valid_hypotheses: int = 0
    num_dropped_points: int = 0
    num_edge_points: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def reason(self) -> str | None:
        """Why nothing was found (None when it was)."""
        return None if self.found else FIT_STATUS[self.status]


def crop_seed(points: np.ndarray, seed: int = 0) -> int:
    """A crop's own seed: ``seed`` mixed with a checksum of its float32 points (the same crop, the same fit)."""
    points = np.ascontiguousarray(np.asarray(points, dtype=np.float32))
    return (zlib.crc32(points.tobytes()) + 1_000_003 * int(seed)) % (2**63 - 1)


def ellipsoid_fit(coeffs: np.ndarray, centroid, scale: float, inliers: np.ndarray, found: bool) -> Fit:
    """The fit of a quadric in the crop's normalised frame (``x' = (x − centroid) / scale``), in metres (NaN where
    not found)."""
    nan3 = np.full(3, np.nan)
    if not found:
        return Fit(False, math.nan, nan3, nan3.copy(), np.full((3, 3), np.nan), np.zeros_like(inliers), 0)
    c = oriented(coeffs)
    a11, a22, a33, d, e, f, g, h, i, j = c
    shape = np.array([[a11, d / 2, e / 2], [d / 2, a22, f / 2], [e / 2, f / 2, a33]])
    half = np.array([g / 2, h / 2, i / 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        center = -np.linalg.solve(shape, half)
        value = j + half @ center
        eigenvalues, eigenvectors = np.linalg.eigh(shape)  # ascending → semi-axes descending
        semiaxes = np.sqrt(-value / eigenvalues)
    if np.linalg.det(eigenvectors) < 0:
        eigenvectors[:, -1] *= -1
    volume = float(quadric_volume(coeffs)) * scale**3
    return Fit(
        found=True,
        volume=volume,
        center=centroid + center * scale,
        semiaxes=semiaxes * scale,
        rotation=eigenvectors,
        inliers=inliers.copy(),
        status=STATUS_FOUND,
    )

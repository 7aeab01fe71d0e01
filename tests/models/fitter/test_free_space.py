"""Free-space evidence: what a camera saw contradicts a solid that would have hidden it, and a solid's back-facing
half cannot have been seen (`models.fitter.scoring.occluded`, `back_facing`; the fitter's ``free_space``)."""

import math

import numpy as np
import pytest

from greenhouse_vision.models.fitter import RansacFitter, metric_quadric
from greenhouse_vision.models.fitter.algebra import monomials
from greenhouse_vision.models.fitter.scoring import back_facing, occluded

# x² + y² + (z − 10)² − 1: a unit sphere 10 units in front of the camera at the origin
SPHERE = np.array([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -20.0, 99.0]])
ORIGIN = np.zeros(3)


def test_occlusion_known_answers_on_a_sphere():
    points = np.array(
        [
            [0.0, 0.0, 9.0],  # its apex: the surface the ray meets first
            [0.0, 0.0, 5.0],  # in front of it
            [3.0, 0.0, 10.0],  # beside it: the ray never enters it
            [0.0, 0.0, 10.0],  # its centre: 1 behind the surface the ray enters
            [0.0, 0.0, 11.0],  # its back: 2 behind
            [0.0, 0.0, 15.0],  # behind it: 6 behind
            [0.0, 0.0, 9.4],  # inside, 0.4 behind the apex
        ]
    )
    design = monomials(points)
    assert occluded(design, SPHERE, ORIGIN, 0.5)[0].tolist() == [False, False, False, True, True, True, False]
    assert occluded(design, SPHERE, ORIGIN, 0.3)[0].tolist() == [False, False, False, True, True, True, True]
    assert occluded(design, -3 * SPHERE, ORIGIN, 0.5)[0].tolist() == occluded(design, SPHERE, ORIGIN, 0.5)[0].tolist()
    # a solid that holds the camera contradicts every point; a camera behind the sphere sees (0, 0, 9) from behind
    assert occluded(design, SPHERE, np.array([0.0, 0.0, 10.0]), 0.5).all()
    behind = occluded(design, SPHERE, np.array([0.0, 0.0, 20.0]), 0.5)[0]
    assert behind[[0, 1, 3]].all() and not behind[4]  # the back is now the front
    # back-facing: the normal along the ray
    facing = back_facing(monomials(np.array([[0.0, 0.0, 9.0], [0.0, 0.0, 11.0], [0.6, 0.0, 10.8]])), SPHERE, ORIGIN)
    assert facing[0].tolist() == [False, True, True]
    assert back_facing(monomials(np.array([[0.0, 0.0, 9.0]])), -SPHERE, ORIGIN)[0].tolist() == [False]


def _occluded_naive(coeffs: np.ndarray, points: np.ndarray, camera: np.ndarray, margin: float) -> np.ndarray:
    """March each ray from the camera to the point in small steps: occluded where f < 0 (inside, for a real
    ellipsoid signed so) somewhere more than ``margin`` before the point."""
    out = np.zeros((len(coeffs), len(points)), bool)
    steps = np.linspace(0.0, 1.0, 20001)
    for h, c in enumerate(coeffs):
        c = -c if c[:3].sum() < 0 else c
        for n, p in enumerate(points):
            length = np.linalg.norm(p - camera)
            along = steps[steps * length < length - margin]
            inside = (monomials(camera + along[:, None] * (p - camera)) @ c) < 0
            out[h, n] = bool(inside.any()) or (monomials(camera[None]) @ c)[0] <= 0
    return out


def test_occlusion_matches_marching_along_each_ray():
    rng = np.random.default_rng(0)
    centers = np.column_stack([rng.uniform(-0.1, 0.1, (5, 2)), rng.uniform(0.6, 1.2, 5)])
    coeffs = []
    for center in centers:
        rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        coeffs.append(metric_quadric(center, rng.uniform(0.02, 0.05, 3), rotation) * rng.choice([-1.0, 1.0]))
    coeffs = np.stack(coeffs)
    points = np.column_stack([rng.uniform(-0.15, 0.15, (60, 2)), rng.uniform(0.5, 1.4, 60)])
    camera = np.array([0.01, -0.02, 0.0])
    fast = occluded(monomials(points), coeffs, camera, 0.004)
    assert np.array_equal(fast, _occluded_naive(coeffs, points, camera, 0.004))
    assert 0 < fast.sum() < fast.size  # both kinds drawn


def _grid_sphere(rng, center, radius, focal=500.0, noise=0.0008):
    """The camera-facing surface of a sphere as a depth camera's pixel grid sees it (depth noise along the rays)."""
    half = int(radius / center[2] * focal) + 2
    cu, cv = (int(round(center[k] / center[2] * focal)) for k in (0, 1))
    uu, vv = np.meshgrid(np.arange(cu - half, cu + half + 1) / focal, np.arange(cv - half, cv + half + 1) / focal)
    rays = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], 1)
    a, b = (rays**2).sum(1), -2 * rays @ center
    disc = b * b - 4 * a * (center @ center - radius**2)
    hit = disc > 0
    depth = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    return rays[hit] * (depth + rng.normal(0, noise, depth.shape))[:, None]


def test_a_skirt_of_mixed_pixels_trailing_behind_the_rim_does_not_inflate_the_fit():
    """A sphere and, just outside its silhouette, a skirt of mixed pixels whose depths run from the rim's to a
    background 10 cm behind (a time-of-flight camera's edge): fitting every point of the crop, the skirt pulls a fit
    without free-space evidence deeper; one with it keeps less than half of that pull, since an inflated solid
    hides the skirt's points (it does not remove it all: a solid that only grazes the skirt hides none of it)."""
    rng = np.random.default_rng(3)
    crops = []
    for _ in range(10):
        surface = _grid_sphere(rng, np.array([0.0, 0.0, 0.9]), 0.03)
        angle, rim = rng.uniform(0, 2 * np.pi, 150), math.asin(0.03 / 0.9) * (1 + rng.uniform(0.0, 0.06, 150))
        rays = np.column_stack([np.tan(rim) * np.cos(angle), np.tan(rim) * np.sin(angle), np.ones(150)])
        crops.append(np.concatenate([surface, rays * (0.9 + rng.uniform(0, 0.1, 150))[:, None]]))
    true = 4 / 3 * math.pi * 0.03**3
    ratios = {}
    for free_space in (None, 1.0):
        fitter = RansacFitter(segment=False, free_space=free_space)
        ratios[free_space] = np.array([fitter.fit(crop, i).volume / true for i, crop in enumerate(crops)])
    pull, kept = np.median(ratios[None]) - 1, np.median(ratios[1.0]) - 1
    assert pull > 0.12 and abs(kept) < 0.5 * pull and abs(kept) < 0.1


def test_background_behind_the_fruit_in_cluttered_crops_is_evidence_against_inflated_fits():
    """realsense_clutter crops hold the board and leaves behind the fruit; the crops' own generator knows the
    truth. Free-space evidence makes the fits closer on the same crops (the default settings otherwise)."""
    from greenhouse_vision.datasets.synthetic import generate_crop, named_set

    crops = [generate_crop(named_set("realsense_clutter"), 2, i) for i in range(60)]
    errors = {}
    for free_space in (None, 1.0):
        fits = RansacFitter(free_space=free_space).fit_many([c.points for c in crops])
        errors[free_space] = np.mean([min(abs(f.volume / c.volume - 1), 1.0) if f.found else 1.0
                                      for f, c in zip(fits, crops)])  # fmt: skip
    assert errors[1.0] < errors[None]


def test_a_neighbour_touching_the_mask_leaves_the_central_fruit():
    """A second fruit touching the first, half of it inside the box: the fit is the central fruit's."""
    rng = np.random.default_rng(5)
    ratios = []
    for i in range(10):
        depth = rng.uniform(0.7, 1.1)
        fruit = _grid_sphere(rng, np.array([0.0, 0.0, depth]), 0.03)
        neighbour = _grid_sphere(rng, np.array([0.06, 0.0, depth + rng.uniform(-0.01, 0.01)]), 0.03)
        crop = np.concatenate([fruit, neighbour[neighbour[:, 0] / neighbour[:, 2] < 0.045 / depth]])
        ratios.append(RansacFitter(segment=False).fit(crop, i).volume / (4 / 3 * math.pi * 0.03**3))
    assert np.median(ratios) == pytest.approx(1.0, abs=0.05) and sum(abs(r - 1) < 0.1 for r in ratios) >= 9


def test_free_space_needs_a_camera_frame_and_can_be_switched_off():
    rng = np.random.default_rng(6)
    crop = _grid_sphere(rng, np.array([0.0, 0.0, 0.8]), 0.03)
    centred = crop - crop.mean(0)  # an object-centred frame: no camera to reason from
    assert RansacFitter()._evidence(centred, np.ones(len(crop), bool), np.zeros(3), 1.0, np.zeros(3)) is None
    assert (
        RansacFitter(free_space=None)._evidence(crop, np.ones(len(crop), bool), np.zeros(3), 1.0, np.zeros(3)) is None
    )
    evidence = RansacFitter(score_points=100)._evidence(crop, np.ones(len(crop), bool), np.zeros(3), 1.0, np.zeros(3))
    assert evidence is not None and len(evidence[0]) <= 100  # an even subset of a large crop
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="free_space must be a number > 0 and finite or None"):
            RansacFitter(free_space=bad)

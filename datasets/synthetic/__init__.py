"""Synthetic fruit: random ellipsoids, a whole-surface sampler and a ray-cast RealSense-like camera."""

from datasets.synthetic.fruit import FRUIT_PRESETS, Ellipsoid, random_rotation, sample_fruit, sample_surface
from datasets.synthetic.raycast import Camera, RaycastConfig, intersect_ellipsoid, render_crop, render_crops
from datasets.synthetic.sets import THESIS_SETS, SyntheticSpec, generate_crop, thesis_sets, write_synthetic_set

__all__ = [
    "FRUIT_PRESETS",
    "THESIS_SETS",
    "Camera",
    "Ellipsoid",
    "RaycastConfig",
    "SyntheticSpec",
    "generate_crop",
    "intersect_ellipsoid",
    "random_rotation",
    "render_crop",
    "render_crops",
    "sample_fruit",
    "sample_surface",
    "thesis_sets",
    "write_synthetic_set",
]

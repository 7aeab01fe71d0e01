"""Synthetic fruit: random ellipsoids, a whole-surface sampler, a ray-cast RealSense-like camera, named and
domain-randomised crop sets."""

from greenhouse_vision.datasets.synthetic.fruit import (
    FRUIT_PRESETS,
    Ellipsoid,
    random_rotation,
    sample_fruit,
    sample_surface,
)
from greenhouse_vision.datasets.synthetic.randomised import DomainRandomisation, randomised_crop
from greenhouse_vision.datasets.synthetic.raycast import (
    Camera,
    RaycastConfig,
    intersect_ellipsoid,
    render_crop,
    render_crops,
)
from greenhouse_vision.datasets.synthetic.sets import (
    NAMED_SETS,
    REALSENSE_SETS,
    THESIS_SETS,
    SyntheticSpec,
    generate_crop,
    named_set,
    thesis_sets,
    write_synthetic_set,
)

__all__ = [
    "FRUIT_PRESETS",
    "NAMED_SETS",
    "REALSENSE_SETS",
    "THESIS_SETS",
    "Camera",
    "DomainRandomisation",
    "Ellipsoid",
    "RaycastConfig",
    "SyntheticSpec",
    "generate_crop",
    "intersect_ellipsoid",
    "named_set",
    "random_rotation",
    "randomised_crop",
    "render_crop",
    "render_crops",
    "sample_fruit",
    "sample_surface",
    "thesis_sets",
    "write_synthetic_set",
]

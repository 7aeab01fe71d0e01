"""Pure, batched torch functions: quadric algebra, distances, sampling and ellipsoid IoU."""

from models.ops.iou import DEFAULT_IOU_SAMPLES, ellipsoid_iou, ellipsoid_iou_grid, inside_ellipsoid
from models.ops.quadric import (
    algebraic_distance,
    coefficients_to_matrix,
    dim_from_coefficients,
    ellipsoid_to_quadric,
    gradient_norm_quadric,
    is_ellipsoid,
    matrix_to_coefficients,
    monomials,
    num_coefficients,
    quadric_distance,
    quadric_invariants,
    quadric_to_ellipsoid,
    quadric_volume,
    sampson_distance,
    unit_ball_volume,
)
from models.ops.sampling import sample_in_ellipsoid, sample_in_unit_ball, sample_subsets, sample_subsets_naive

__all__ = [
    "DEFAULT_IOU_SAMPLES",
    "algebraic_distance",
    "coefficients_to_matrix",
    "dim_from_coefficients",
    "ellipsoid_iou",
    "ellipsoid_iou_grid",
    "ellipsoid_to_quadric",
    "gradient_norm_quadric",
    "inside_ellipsoid",
    "is_ellipsoid",
    "matrix_to_coefficients",
    "monomials",
    "num_coefficients",
    "quadric_distance",
    "quadric_invariants",
    "quadric_to_ellipsoid",
    "quadric_volume",
    "sample_in_ellipsoid",
    "sample_in_unit_ball",
    "sample_subsets",
    "sample_subsets_naive",
    "sampson_distance",
    "unit_ball_volume",
]

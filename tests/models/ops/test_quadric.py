import math

import pytest
import torch

from greenhouse_vision.models.ops import (
    algebraic_distance,
    coefficients_to_matrix,
    ellipsoid_to_quadric,
    gradient_norm_quadric,
    is_ellipsoid,
    matrix_to_coefficients,
    monomials,
    quadric_distance,
    quadric_invariants,
    quadric_to_ellipsoid,
    quadric_volume,
    sampson_distance,
    unit_ball_volume,
)
from tests.conftest import random_ellipsoids


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ellipsoid_quadric_round_trip(dim, dtype, generator):
    center, semiaxes, rotation = random_ellipsoids(16, dim, generator, dtype)
    coefficients = ellipsoid_to_quadric(center, semiaxes, rotation)
    assert coefficients.dtype == dtype and coefficients.shape == (16, 6 if dim == 2 else 10)
    # Any scale and sign of the coefficients describes the same ellipsoid.
    c, a, r = quadric_to_ellipsoid(-7.5 * coefficients)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(c, center, atol=tol, rtol=tol)
    torch.testing.assert_close(a, semiaxes, atol=tol, rtol=tol)
    # Axis directions match up to sign; det = +1.
    torch.testing.assert_close(
        (r.transpose(1, 2) @ rotation).abs(), torch.eye(dim, dtype=dtype).expand(16, -1, -1), atol=10 * tol, rtol=0
    )
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(16, dtype=dtype), atol=tol, rtol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_matrix_round_trip_and_monomials(dim, generator):
    coefficients = torch.randn(5, 6 if dim == 2 else 10, generator=generator, dtype=torch.float64)
    matrix = coefficients_to_matrix(coefficients)
    torch.testing.assert_close(matrix, matrix.transpose(1, 2))
    torch.testing.assert_close(matrix_to_coefficients(matrix), coefficients)
    x = torch.randn(5, 7, dim, generator=generator, dtype=torch.float64)
    homogeneous = torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)
    direct = torch.einsum("bni,bij,bnj->bn", homogeneous, matrix, homogeneous)
    torch.testing.assert_close((monomials(x) * coefficients.unsqueeze(1)).sum(-1), direct)


def test_invariants_accept_ellipsoids_reject_others(generator):
    center, semiaxes, rotation = random_ellipsoids(32, 3, generator)
    coefficients = ellipsoid_to_quadric(center, semiaxes, rotation)
    assert is_ellipsoid(coefficients).all()
    assert is_ellipsoid(-1e-6 * coefficients).all() and is_ellipsoid(1e6 * coefficients).all()
    one_sheet = torch.tensor([1.0, 1.0, -1.0, 0, 0, 0, 0, 0, 0, -1.0])  # x² + y² − z² = 1
    two_sheet = torch.tensor([1.0, -1.0, -1.0, 0, 0, 0, 0, 0, 0, -1.0])
    imaginary = torch.tensor([1.0, 1.0, 1.0, 0, 0, 0, 0, 0, 0, 1.0])  # x² + y² + z² = −1
    cylinder = torch.tensor([1.0, 1.0, 0.0, 0, 0, 0, 0, 0, 0, -1.0])
    point = torch.tensor([1.0, 1.0, 1.0, 0, 0, 0, 0, 0, 0, 0.0])
    # 5x² − y² − z² = 1: two sheets whose tr A · det A = 3 · 5 > 0 and det M < 0; only I2 = −9 tells
    steep = torch.tensor([5.0, -1.0, -1.0, 0, 0, 0, 0, 0, 0, -1.0])
    assert not is_ellipsoid(torch.stack([one_sheet, two_sheet, imaginary, cylinder, point, steep])).any()


def test_conic_invariants():
    ellipse = torch.tensor([1.0, 4.0, 0.0, 0.0, 0.0, -1.0])
    hyperbola = torch.tensor([1.0, -4.0, 0.0, 0.0, 0.0, -1.0])
    imaginary = torch.tensor([1.0, 4.0, 0.0, 0.0, 0.0, 1.0])
    parabola = torch.tensor([1.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    assert is_ellipsoid(torch.stack([ellipse, -3 * ellipse])).all()
    assert not is_ellipsoid(torch.stack([hyperbola, imaginary, parabola])).any()


@pytest.mark.parametrize("dim", [2, 3])
def test_volume_from_coefficients(dim, generator):
    center, semiaxes, rotation = random_ellipsoids(8, dim, generator)
    coefficients = ellipsoid_to_quadric(center, semiaxes, rotation)
    expected = unit_ball_volume(dim) * semiaxes.prod(-1)
    torch.testing.assert_close(quadric_volume(coefficients), expected, rtol=1e-10, atol=0)
    torch.testing.assert_close(quadric_volume(-0.01 * coefficients), expected, rtol=1e-10, atol=0)
    hyperboloid = torch.tensor([[1.0, 1.0, -1.0, 0, 0, 0, 0, 0, 0, -1.0]], dtype=torch.float64)
    if dim == 3:
        assert torch.isnan(quadric_volume(hyperboloid)).all()


def test_volume_gradcheck():
    center = torch.tensor([[0.1, 0.2, 1.0]], dtype=torch.float64)
    semiaxes = torch.tensor([[0.03, 0.029, 0.0299]], dtype=torch.float64)  # nearly spherical
    coefficients = ellipsoid_to_quadric(center, semiaxes, torch.eye(3, dtype=torch.float64)[None])
    coefficients = coefficients.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(quadric_volume, (coefficients,))
    # The same volume, differentiated through the ellipsoid parameters.
    semiaxes = semiaxes.clone().requires_grad_(True)
    volume = quadric_volume(ellipsoid_to_quadric(center, semiaxes, torch.eye(3, dtype=torch.float64)[None]))
    (grad,) = torch.autograd.grad(volume.sum(), semiaxes)
    expected = 4 / 3 * math.pi * semiaxes.prod() / semiaxes
    torch.testing.assert_close(grad, expected.detach())


def test_sampson_distance_of_sphere_is_radial_to_first_order(generator):
    radius = 0.03
    coefficients = ellipsoid_to_quadric(
        torch.zeros(1, 3, dtype=torch.float64),
        torch.full((1, 3), radius, dtype=torch.float64),
        torch.eye(3, dtype=torch.float64)[None],
    )[:, None]  # (1, 1, 10)
    direction = torch.randn(1, 50, 3, generator=generator, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    offset = 1e-4 * torch.randn(1, 50, 1, generator=generator, dtype=torch.float64)
    points = direction * (radius + offset)
    distance = sampson_distance(points, coefficients)[0, 0]
    torch.testing.assert_close(distance, offset.abs().flatten(), rtol=5e-3, atol=1e-9)
    # The gradient-norm quadric equals ‖∇f‖² computed by autograd.
    x = points.clone().requires_grad_(True)
    f = (monomials(x) * coefficients[0]).sum(-1)
    (gradient,) = torch.autograd.grad(f.sum(), x)
    g = (monomials(points) * gradient_norm_quadric(coefficients)[0]).sum(-1)
    torch.testing.assert_close(g, gradient.square().sum(-1))


def test_distance_shapes_and_errors(generator):
    points = torch.randn(2, 11, 3, generator=generator)
    coefficients = torch.randn(2, 5, 10, generator=generator)
    assert algebraic_distance(points, coefficients).shape == (2, 5, 11)
    assert quadric_distance(points, coefficients, "sampson").shape == (2, 5, 11)
    with pytest.raises(ValueError, match="residual must be one of"):
        quadric_distance(points, coefficients, "geometric")
    with pytest.raises(ValueError, match="6 \\(conic\\) or 10 \\(quadric\\)"):
        quadric_volume(torch.zeros(3, 7))
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        monomials(torch.zeros(4, 4))


def test_invariants_are_rotation_invariant(generator):
    center, semiaxes, rotation = random_ellipsoids(4, 3, generator)
    base = ellipsoid_to_quadric(center, semiaxes, torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
    turned = ellipsoid_to_quadric(center, semiaxes, rotation)
    for a, b in zip(quadric_invariants(base), quadric_invariants(turned)):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("dim", [2, 3])
def test_closed_forms_match_their_naive_twins(dim, generator):
    from greenhouse_vision.models.ops.quadric import (
        eigenvalue_range_from_invariants,
        gradient_norm_quadric_naive,
        quadric_volume_naive,
        shape_eigenvalue_range,
        shape_eigenvalue_range_naive,
        shape_invariants,
        shape_invariants_naive,
    )

    center, semiaxes, rotation = random_ellipsoids(6, dim, generator)
    ellipsoids = ellipsoid_to_quadric(center, semiaxes, rotation)
    others = torch.randn(6, ellipsoids.shape[-1], generator=generator, dtype=torch.float64)  # mostly not ellipsoids
    # exact spheres (equal eigenvalues: the trigonometric method's 0/0), in both precisions' ranges of radius
    spheres = torch.zeros(3, ellipsoids.shape[-1], dtype=torch.float64)
    spheres[:, :dim] = torch.tensor([4.0, 1 / 5.76, 1e-3]).view(-1, 1)
    spheres[:, -1] = -1.0
    coefficients = torch.cat([ellipsoids, others, spheres])
    for fast, naive in zip(shape_invariants(coefficients), shape_invariants_naive(coefficients)):
        torch.testing.assert_close(fast, naive, rtol=1e-9, atol=1e-12)
    for fast, naive in zip(shape_eigenvalue_range(coefficients), shape_eigenvalue_range_naive(coefficients)):
        torch.testing.assert_close(fast, naive, rtol=1e-7, atol=1e-9)
    # the axis filter's range from I1, I2, I3 (the characteristic polynomial): the same eigenvalues, spheres too
    trace, minors, det, _, _ = shape_invariants(coefficients)
    from_invariants = eigenvalue_range_from_invariants(trace, minors, det, dim)
    for fast, naive in zip(from_invariants, shape_eigenvalue_range_naive(coefficients)):
        torch.testing.assert_close(fast, naive, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(quadric_volume(coefficients), quadric_volume_naive(coefficients), equal_nan=True)
    assert torch.isfinite(quadric_volume(coefficients[:6])).all() and torch.isnan(quadric_volume(coefficients)).any()
    assert torch.isfinite(quadric_volume(coefficients[-3:])).all()
    # spheroids (two equal semi-axes, rotated): rounding puts the trigonometric method's cos 3φ just past ±1
    turned, _ = torch.linalg.qr(torch.randn(64, dim, dim, generator=generator, dtype=torch.float64))
    a, b = 0.02 + 0.03 * torch.rand(2, 64, 1, generator=generator, dtype=torch.float64)
    for axes in (torch.cat([a, a, b][:dim], -1), torch.cat([a, b, b][-dim:], -1)):
        spheroids = ellipsoid_to_quadric(torch.zeros(64, dim, dtype=torch.float64), axes, turned)
        for fast, naive in zip(shape_eigenvalue_range(spheroids), shape_eigenvalue_range_naive(spheroids)):
            torch.testing.assert_close(fast, naive, rtol=1e-6, atol=0)
    # any leading dimensions: (2, 3, P) as six quadrics
    stacked = ellipsoids.reshape(2, 3, -1)
    torch.testing.assert_close(quadric_volume_naive(stacked), quadric_volume(stacked))
    # a point (xᵀx = 0: r² = 0 exactly) and an imaginary sphere (xᵀx + 1 = 0) have no volume in either form
    degenerate = torch.zeros(2, ellipsoids.shape[-1], dtype=torch.float64)
    degenerate[:, :dim] = 1.0
    degenerate[1, -1] = 1.0
    assert torch.isnan(quadric_volume(degenerate)).all() and torch.isnan(quadric_volume_naive(degenerate)).all()
    for low, high in [shape_eigenvalue_range(spheres), shape_eigenvalue_range(spheres.float())]:
        torch.testing.assert_close(low.double(), spheres[:, 0], rtol=1e-6, atol=0)
        torch.testing.assert_close(high.double(), spheres[:, 0], rtol=1e-6, atol=0)
    points = torch.randn(40, dim, generator=generator, dtype=torch.float64)
    gradient = gradient_norm_quadric(coefficients)
    for theta, g in zip(coefficients, gradient):
        torch.testing.assert_close(monomials(points) @ g, gradient_norm_quadric_naive(theta, points))

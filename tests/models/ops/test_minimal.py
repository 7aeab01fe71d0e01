"""Minimal-sample quadric solves: known quadrics recovered exactly, singular samples flagged, gradients checked."""

import torch

from greenhouse_vision.models.ops import monomials
from greenhouse_vision.models.ops.minimal import solve_minimal, solve_minimal_differentiable, solve_minimal_naive

# x²/a² + y²/b² + z²/c² − 1 = 0 in DESIGN's order (x², y², z², xy, xz, yz, x, y, z, 1), shifted by (u, v, w) so that
# the linear terms are not zero: the constant is then (u/a)² + (v/b)² + (w/c)² − 1, which must be scaled to −1
A, B, C = 0.5, 0.8, 1.1
SHIFT = torch.tensor([0.1, -0.2, 0.15], dtype=torch.float64)


def _ellipsoid_coefficients(dim=3) -> torch.Tensor:
    """The shifted axis-aligned ellipsoid (or ellipse) with the constant coefficient scaled to −1."""
    axes = torch.tensor([A, B, C][:dim], dtype=torch.float64)
    shift = SHIFT[:dim]
    squares = 1 / axes**2
    linear = -2 * shift / axes**2
    constant = (shift**2 / axes**2).sum() - 1
    cross = torch.zeros(3 if dim == 3 else 1, dtype=torch.float64)
    coefficients = torch.cat([squares, cross, linear, constant.view(1)])
    return coefficients / -constant


def _points_on_it(count, dim=3, seed=0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    direction = torch.randn(count, dim, generator=generator, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    return SHIFT[:dim] + direction * torch.tensor([A, B, C][:dim], dtype=torch.float64)


def test_nine_points_on_an_ellipsoid_give_its_coefficients_with_constant_minus_one():
    rows = monomials(_points_on_it(9))  # (9, 10)
    coefficients, ok = solve_minimal(rows)
    assert coefficients.shape == (10,) and ok.shape == () and bool(ok)
    torch.testing.assert_close(coefficients, _ellipsoid_coefficients(), rtol=1e-9, atol=1e-9)
    assert coefficients[-1] == -1.0
    # every sample point lies on the solved quadric: f(x) = 0
    torch.testing.assert_close(rows @ coefficients, torch.zeros(9, dtype=torch.float64), atol=1e-10, rtol=0)


def test_five_points_on_an_ellipse_in_2d():
    rows = monomials(_points_on_it(5, dim=2))  # (5, 6)
    coefficients, ok = solve_minimal(rows)
    assert bool(ok) and coefficients.shape == (6,)
    torch.testing.assert_close(coefficients, _ellipsoid_coefficients(dim=2), rtol=1e-9, atol=1e-9)


def test_batches_of_any_leading_shape_agree_with_one_solve_per_sample():
    points = torch.stack([torch.stack([_points_on_it(9, seed=3 * i + j) for j in range(3)]) for i in range(2)])
    rows = monomials(points)  # (2, 3, 9, 10)
    rows = rows + 0.01 * torch.randn(rows.shape, generator=torch.Generator().manual_seed(1), dtype=rows.dtype)
    coefficients, ok = solve_minimal(rows)
    expected, expected_ok = solve_minimal_naive(rows)
    assert coefficients.shape == (2, 3, 10) and ok.shape == (2, 3) and ok.all()
    torch.testing.assert_close(coefficients, expected, rtol=1e-8, atol=1e-10)
    assert torch.equal(ok, expected_ok)
    differentiable, differentiable_ok = solve_minimal_differentiable(rows)
    assert differentiable.shape == (2, 3, 10) and torch.equal(differentiable_ok, ok)
    torch.testing.assert_close(differentiable, coefficients, rtol=1e-10, atol=1e-12)
    # one NaN sample among them is flagged alone, by all three solves
    broken = rows.clone()
    broken[1, 2, 4, 4] = float("nan")
    for solve in (solve_minimal, solve_minimal_naive, solve_minimal_differentiable):
        assert solve(broken)[1].tolist() == [[True, True, True], [True, True, False]], solve.__name__
    for i in range(2):
        for j in range(3):
            alone, _ = solve_minimal(rows[i, j])
            torch.testing.assert_close(coefficients[i, j], alone, rtol=1e-10, atol=1e-12)


def _singular_batch() -> torch.Tensor:
    """Three samples: good, a repeated point (rank-deficient), NaN rows."""
    good = monomials(_points_on_it(9, seed=5))
    repeated = monomials(torch.cat([_points_on_it(8, seed=6), _points_on_it(8, seed=6)[:1]]))
    nan = good.clone()
    nan[2, 4] = float("nan")
    return torch.stack([good, repeated, nan])


def test_singular_and_non_finite_samples_are_flagged_and_zeroed():
    rows = _singular_batch()
    for solve in (solve_minimal, solve_minimal_naive, solve_minimal_differentiable):
        coefficients, ok = solve(rows)
        assert ok.tolist() == [True, False, False], solve.__name__
        assert torch.isfinite(coefficients).all()
        assert (coefficients[1:, :-1] == 0).all() and (coefficients[:, -1] == -1).all()
        torch.testing.assert_close(coefficients[0], _ellipsoid_coefficients(), rtol=1e-8, atol=1e-8)


def test_float32_solves_like_float64():
    rows = monomials(_points_on_it(9, seed=7))
    single, ok = solve_minimal(rows.float())
    assert single.dtype == torch.float32 and bool(ok)
    torch.testing.assert_close(single.double(), solve_minimal(rows)[0], rtol=1e-3, atol=1e-4)


def test_the_differentiable_solve_has_the_solves_values_and_its_true_gradients():
    rows = monomials(torch.stack([_points_on_it(9, seed=s) for s in (8, 9)]))
    rows = rows + 0.02 * torch.randn(rows.shape, generator=torch.Generator().manual_seed(2), dtype=rows.dtype)
    coefficients, ok = solve_minimal_differentiable(rows)
    torch.testing.assert_close(coefficients, solve_minimal(rows)[0], rtol=1e-10, atol=1e-12)
    assert ok.all() and not ok.requires_grad
    weights = torch.randn(2, 10, generator=torch.Generator().manual_seed(3), dtype=torch.float64)

    def loss(r):
        return (solve_minimal_differentiable(r)[0] * weights).sum()

    assert torch.autograd.gradcheck(loss, (rows.clone().requires_grad_(),), eps=1e-6, atol=1e-5)
    # the gradient equals the plain solve's autograd gradient
    given = rows.clone().requires_grad_()
    loss(given).backward()
    plain = rows.clone().requires_grad_()
    (solve_minimal(plain)[0] * weights).sum().backward()
    torch.testing.assert_close(given.grad, plain.grad, rtol=1e-8, atol=1e-10)
    assert (given.grad[..., -1] == 0).all()  # the constant column is not part of the system


def test_a_singular_sample_gets_a_zero_gradient_and_leaves_the_others_finite():
    rows = _singular_batch()[:2].clone().requires_grad_()
    coefficients, ok = solve_minimal_differentiable(rows)
    coefficients.sum().backward()
    assert ok.tolist() == [True, False]
    assert torch.isfinite(rows.grad).all()
    assert (rows.grad[1] == 0).all() and (rows.grad[0] != 0).any()

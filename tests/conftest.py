import math
from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def random_rotation(batch: int, dim: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(batch, dim, dim, generator=generator, dtype=dtype))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    q[..., -1] *= torch.sign(torch.linalg.det(q)).unsqueeze(-1)
    return q


def random_ellipsoids(batch: int, dim: int = 3, generator=None, dtype=torch.float64):
    """Centres near 1 m in front of the camera, semi-axes 20–40 mm (ratio < 2), random rotations."""
    generator = generator or torch.Generator().manual_seed(0)
    center = torch.randn(batch, dim, generator=generator, dtype=dtype) * 0.05
    center[:, -1] += 1.0
    semiaxes = 0.02 + 0.02 * torch.rand(batch, dim, generator=generator, dtype=dtype)
    semiaxes = semiaxes.sort(dim=-1, descending=True).values
    return center, semiaxes, random_rotation(batch, dim, generator, dtype)


def surface_points(center, semiaxes, rotation, num_points: int, generator, cap: float | None = None):
    """Points on the ellipsoids' surfaces; ``cap`` keeps only directions with u_z < cap (a partial view)."""
    batch, dim = center.shape
    u = torch.randn(batch, num_points * 4, dim, generator=generator, dtype=center.dtype)
    u = u / u.norm(dim=-1, keepdim=True)
    if cap is not None:
        order = torch.argsort((u[..., -1] >= cap).to(torch.int8), dim=1, stable=True)
        u = u.gather(1, order.unsqueeze(-1).expand_as(u))
    u = u[:, :num_points]
    return center.unsqueeze(1) + (u * semiaxes.unsqueeze(1)) @ rotation.transpose(1, 2)


def pytest_collection_modifyitems(config, items):
    """``gpu`` tests run only where CUDA is (the device machine); elsewhere they are skipped, never failed."""
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seeded_global_rng():
    """Every test starts from the same global torch RNG state (module init, dropout), so none depends on which
    tests ran before it."""
    torch.manual_seed(0)


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)


def sphere_volume(radius: float) -> float:
    return 4 / 3 * math.pi * radius**3


@pytest.fixture(scope="module")
def hypotheses():
    """Two noisy partial views with 15 % outliers, normalised, and 64 minimal-sample hypotheses each (the fitters'
    hypothesis operations are tested on them, torch and numpy alike)."""
    from greenhouse_vision.models.ellipsoid import prepare_points
    from greenhouse_vision.models.ops import sample_subsets
    from greenhouse_vision.models.ops.hypotheses import far_design
    from greenhouse_vision.models.ops.minimal import solve_minimal

    generator = torch.Generator().manual_seed(3)
    center, semiaxes, rotation = random_ellipsoids(2, 3, generator)
    points = surface_points(center, semiaxes, rotation, 120, generator, cap=0.2)
    points = points + 5e-4 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    points[:, :18] = center.unsqueeze(1) + 0.06 * torch.randn(2, 18, 3, generator=generator, dtype=points.dtype)
    mask = torch.ones(2, 120, dtype=torch.bool)
    mask[1, 100:] = False
    prepared = prepare_points(points, mask, 3, 9)
    design = far_design(prepared.normalized, prepared.mask)
    subsets = sample_subsets(prepared.mask, 64, 9, generator)
    rows = design.gather(1, subsets.reshape(2, -1, 1).expand(-1, -1, 10)).view(2, 64, 9, 10)
    coefficients, ok = solve_minimal(rows)
    return prepared, design, rows, coefficients, ok

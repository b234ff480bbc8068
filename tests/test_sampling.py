"""Surface sampling: counts, determinism, points on the mesh, uniformity by area, gradients."""

from __future__ import annotations

import pytest
import torch

from primocap.errors import PrimocapError
from primocap.geometry.sampling import (
    interpolate_barycentric,
    sample_surface,
    sample_surface_barycentric,
    sample_surface_padded,
    triangle_areas,
)


def unit_cube() -> tuple[torch.Tensor, torch.Tensor]:
    """[0, 1]^3 cube: (8, 3) float64 vertices, (12, 3) faces (two triangles per side)."""
    v = torch.tensor(
        [[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)], dtype=torch.float64
    )  # index = 4x + 2y + z
    quads = [
        (0, 1, 3, 2),  # x = 0
        (4, 6, 7, 5),  # x = 1
        (0, 4, 5, 1),  # y = 0
        (2, 3, 7, 6),  # y = 1
        (0, 2, 6, 4),  # z = 0
        (1, 5, 7, 3),  # z = 1
    ]
    f = [[a, b, c] for a, b, c, d in quads] + [[a, c, d] for a, b, c, d in quads]
    return v, torch.tensor(f, dtype=torch.long)


def two_triangles() -> tuple[torch.Tensor, torch.Tensor]:
    """Two disjoint triangles in z = 0 with areas 1.5 and 0.5 (ratio 3:1)."""
    v = torch.tensor([[0, 0, 0], [3, 0, 0], [0, 1, 0], [10, 0, 0], [11, 0, 0], [10, 1, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [3, 4, 5]])
    return v, f


def test_triangle_areas_cube_and_batch():
    v, f = unit_cube()
    a = triangle_areas(v, f)
    assert a.shape == (12,)
    torch.testing.assert_close(a, torch.full((12,), 0.5, dtype=torch.float64))
    vb = torch.stack([v, 2.0 * v, 3.0 * v])  # (T, V, 3)
    ab = triangle_areas(vb, f)
    assert ab.shape == (3, 12)
    torch.testing.assert_close(ab.sum(-1), torch.tensor([6.0, 24.0, 54.0], dtype=torch.float64))


def test_counts_int_sequence_and_padded():
    v, f = unit_cube()
    V = torch.stack([v, v + 1.0, 0.5 * v])
    g = torch.Generator().manual_seed(0)
    out = sample_surface(V, f, [5, 0, 17], generator=g)
    assert [o.shape for o in out] == [(5, 3), (0, 3), (17, 3)]
    out = sample_surface(V, f, 9, generator=g)
    assert [o.shape for o in out] == [(9, 3)] * 3
    padded = sample_surface_padded(V, f, 11, generator=g)
    assert padded.shape == (3, 11, 3) and padded.dtype == torch.float64
    fi, b = sample_surface_barycentric(V, f, torch.tensor([1, 2, 3]), generator=g)
    assert [x.shape for x in fi] == [(1,), (2,), (3,)] and [x.shape for x in b] == [(1, 3), (2, 3), (3, 3)]
    assert all(x.dtype == torch.long for x in fi)


def test_deterministic_with_seeded_generator():
    v, f = unit_cube()
    V = torch.stack([v, 2 * v])
    a = sample_surface(V, f, [100, 50], generator=torch.Generator().manual_seed(123))
    b = sample_surface(V, f, [100, 50], generator=torch.Generator().manual_seed(123))
    c = sample_surface(V, f, [100, 50], generator=torch.Generator().manual_seed(124))
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    assert not torch.equal(a[0], c[0])
    p1 = sample_surface_padded(V, f, 64, generator=torch.Generator().manual_seed(5))
    p2 = sample_surface_padded(V, f, 64, generator=torch.Generator().manual_seed(5))
    assert torch.equal(p1, p2)


def test_points_lie_on_cube_mesh():
    v, f = unit_cube()
    fi, b = sample_surface_barycentric(v[None], f, 2000, generator=torch.Generator().manual_seed(1))
    fi, b = fi[0], b[0]
    assert (b >= 0).all() and (b <= 1).all()
    torch.testing.assert_close(b.sum(-1), torch.ones(2000, dtype=torch.float64))
    p = interpolate_barycentric(v, f, fi, b)
    # distance to the plane of the sampled triangle is ~0
    tri = v[f[fi]]  # (N, 3, 3)
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    n = n / n.norm(dim=-1, keepdim=True)
    plane_dist = ((p - tri[:, 0]) * n).sum(-1).abs()
    assert plane_dist.max() < 1e-12
    # inside the cube, and on its boundary (some coordinate is 0 or 1)
    assert (p >= -1e-12).all() and (p <= 1 + 1e-12).all()
    on_side = ((p.abs() < 1e-12) | ((p - 1).abs() < 1e-12)).any(dim=-1)
    assert on_side.all()
    # every side of the cube gets about 1/6 of the samples
    counts = torch.bincount(fi % 6, minlength=6).double() / 2000
    assert (counts - 1 / 6).abs().max() < 0.05


def test_area_uniformity_3_to_1_and_per_frame_areas():
    v, f = two_triangles()
    # frame 1: the big triangle shrunk to 1/9 of its area (scale 1/3 about vertex 0) -> 1:3
    v1 = v.clone()
    v1[:3] = v1[:3] / 3.0
    V = torch.stack([v, v1])
    torch.testing.assert_close(triangle_areas(V, f), torch.tensor([[1.5, 0.5], [1.5 / 9, 0.5]], dtype=torch.float64))
    fi, _ = sample_surface_barycentric(V, f, 20000, generator=torch.Generator().manual_seed(2))
    frac0 = (fi[0] == 0).double().mean().item()
    frac1 = (fi[1] == 0).double().mean().item()
    assert abs(frac0 - 0.75) < 0.015  # std is 0.003
    assert abs(frac1 - 0.25) < 0.015


def test_uniform_within_triangle():
    v, f = two_triangles()
    fi, b = sample_surface_barycentric(v[None], f[:1], 20000, generator=torch.Generator().manual_seed(3))
    p = interpolate_barycentric(v, f[:1], fi[0], b[0])
    # the mean of uniform samples is the centroid; each barycentric weight has mean 1/3
    torch.testing.assert_close(p.mean(0), v[:3].mean(0), atol=0.02, rtol=0)
    torch.testing.assert_close(b[0].mean(0), torch.full((3,), 1 / 3, dtype=torch.float64), atol=0.01, rtol=0)
    # fraction of samples in the half-area sub-triangle near the right angle: sqrt(1/2) scaling
    inner = (b[0][:, 0] >= 1 - 2**-0.5).double().mean().item()
    assert abs(inner - 0.5) < 0.015


def test_differentiable_wrt_vertices():
    v, f = unit_cube()
    V = torch.stack([v, 1.5 * v]).requires_grad_(True)
    g = torch.Generator().manual_seed(4)
    fi, b = sample_surface_barycentric(V, f, 7, generator=g)
    pts = sample_surface(V, f, 7, generator=torch.Generator().manual_seed(4))
    pts[1].sum().backward()
    assert V.grad[0].abs().sum() == 0
    # d(sum of points)/d(vertex) = sum of its barycentric weights (for each coordinate)
    w = torch.zeros(8, dtype=torch.float64).index_add_(0, f[fi[1]].reshape(-1), b[1].reshape(-1))
    torch.testing.assert_close(V.grad[1], w[:, None].expand(8, 3))

    def fn(x):
        return interpolate_barycentric(x, f, fi[0], b[0])

    assert torch.autograd.gradcheck(fn, (v.clone().requires_grad_(True),))


def test_reevaluate_on_other_vertices():
    v, f = unit_cube()
    fi, b = sample_surface_barycentric(v[None], f, 30, generator=torch.Generator().manual_seed(6))
    shifts = torch.tensor([[0.0, 0, 0], [1, 2, 3], [-1, 0, 0.5]], dtype=torch.float64)
    seq = v[None] + shifts[:, None]  # (T, V, 3)
    p = interpolate_barycentric(seq, f, fi[0], b[0])  # shared samples -> (T, N, 3)
    assert p.shape == (3, 30, 3)
    torch.testing.assert_close(p - shifts[:, None], p[0].expand(3, 30, 3))
    # per-frame samples (T, N) evaluate the matching frame
    fi3, b3 = sample_surface_barycentric(seq, f, 30, generator=torch.Generator().manual_seed(7))
    p3 = interpolate_barycentric(seq, f, torch.stack(fi3), torch.stack(b3))
    for t in range(3):
        torch.testing.assert_close(p3[t], interpolate_barycentric(seq[t], f, fi3[t], b3[t]))


def test_float32_and_sampling_errors():
    v, f = unit_cube()
    pts = sample_surface(v[None].float(), f, 10, generator=torch.Generator().manual_seed(0))
    assert pts[0].dtype == torch.float32
    with pytest.raises(PrimocapError, match="frame 1"):
        sample_surface(torch.stack([v, torch.zeros_like(v)]), f, 5)
    with pytest.raises(PrimocapError, match="negative"):
        sample_surface(v[None], f, [-1])
    with pytest.raises(PrimocapError, match="2 entries"):
        sample_surface(v[None], f, [1, 2])
    with pytest.raises(PrimocapError, match=r"\(T, V, 3\)"):
        sample_surface(v, f, 5)
    with pytest.raises(PrimocapError, match="vertices"):
        sample_surface(v[None], f + 8, 5)
    with pytest.raises(PrimocapError, match=r"\(F, 3\)"):
        triangle_areas(v, f[:, :2])
    with pytest.raises(PrimocapError, match="one int"):
        sample_surface_padded(v[None], f, [3])

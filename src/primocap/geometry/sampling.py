"""Uniform-by-area sampling of points on triangle-mesh surfaces.

Shapes follow pytorch3d's style: ``T`` frames, ``V`` vertices, ``F`` faces, ``N`` samples.
Coordinates are in metres (the package convention); areas are in square metres.

A surface sample is a face index and barycentric weights ``(w0, w1, w2)`` (summing to 1,
all >= 0) on that face's vertices ``faces[f] = (i0, i1, i2)``:
``p = w0 * v[i0] + w1 * v[i1] + w2 * v[i2]``.
Faces are drawn with probability proportional to their area in the frame being sampled, and
the weights uniformly on the triangle with the square-root trick (Osada et al. 2002):
``u, v ~ U(0, 1)``, ``w = (1 - sqrt(u), sqrt(u) (1 - v), sqrt(u) v)``.

The random draws never depend on the vertices' gradients: the sampled points are a fixed
linear function of the vertices, so they are differentiable with respect to the vertices
(the face choice and the weights are held fixed). To evaluate the *same* surface samples on
another vertex set (e.g. ground-truth surface samples through a sequence, with fixed
correspondence), draw ``(face_idx, bary)`` once with :func:`sample_surface_barycentric` and
evaluate them with :func:`interpolate_barycentric`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from primocap.errors import PrimocapError

__all__ = [
    "triangle_areas",
    "sample_surface_barycentric",
    "interpolate_barycentric",
    "sample_surface",
    "sample_surface_padded",
]


def _check_faces(faces: torch.Tensor, num_vertices: int) -> None:
    if not isinstance(faces, torch.Tensor) or faces.ndim != 2 or faces.shape[1] != 3:
        shape = tuple(faces.shape) if isinstance(faces, torch.Tensor) else type(faces).__name__
        raise PrimocapError(f"faces must be an (F, 3) integer tensor, got {shape}")
    if faces.dtype.is_floating_point or faces.dtype == torch.bool or faces.dtype.is_complex:
        raise PrimocapError(f"faces must be an integer tensor, got dtype {faces.dtype}")
    if faces.shape[0] == 0:
        raise PrimocapError("faces is empty (F = 0): there is no surface to sample")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= num_vertices:
        raise PrimocapError(f"faces index vertices in [{lo}, {hi}] but there are {num_vertices} vertices")


def _check_vertices(vertices: torch.Tensor, name: str = "vertices", min_ndim: int = 2) -> None:
    if not isinstance(vertices, torch.Tensor):
        raise PrimocapError(f"{name} must be a torch tensor, got {type(vertices).__name__}")
    if vertices.ndim < min_ndim or vertices.shape[-1] != 3:
        want = "(T, V, 3)" if min_ndim == 3 else "(..., V, 3)"
        raise PrimocapError(f"{name} must have shape {want}, got {tuple(vertices.shape)}")
    if not vertices.dtype.is_floating_point:
        raise PrimocapError(f"{name} must be a floating-point tensor, got dtype {vertices.dtype}")


def triangle_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area of every triangle.

    Args:
        vertices: ``(..., V, 3)`` float, metres (any leading batch dimensions, e.g. ``(T, V, 3)``).
        faces: ``(F, 3)`` long, vertex indices.

    Returns:
        ``(..., F)`` areas in square metres, ``0.5 * |(v1 - v0) x (v2 - v0)|``;
        differentiable with respect to ``vertices`` (except at degenerate triangles).
    """
    _check_vertices(vertices)
    _check_faces(faces, vertices.shape[-2])
    faces = faces.to(device=vertices.device, dtype=torch.long)
    v0 = vertices[..., faces[:, 0], :]
    v1 = vertices[..., faces[:, 1], :]
    v2 = vertices[..., faces[:, 2], :]
    return 0.5 * torch.linalg.cross(v1 - v0, v2 - v0, dim=-1).norm(dim=-1)


def _num_points_list(num_points: int | Sequence[int], T: int) -> list[int]:
    if isinstance(num_points, bool):
        raise PrimocapError(f"num_points must be an int or a sequence of {T} ints, got a bool")
    if isinstance(num_points, int):
        counts = [num_points] * T
    elif isinstance(num_points, torch.Tensor):
        counts = [int(n) for n in num_points.reshape(-1).tolist()]
    else:
        try:
            counts = [int(n) for n in num_points]
        except TypeError as exc:
            raise PrimocapError(
                f"num_points must be an int or a sequence of {T} ints, got {type(num_points).__name__}"
            ) from exc
    if len(counts) != T:
        raise PrimocapError(f"num_points has {len(counts)} entries but there are {T} frames")
    for t, n in enumerate(counts):
        if n < 0:
            raise PrimocapError(f"num_points for frame {t} is negative ({n})")
    return counts


def sample_surface_barycentric(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    num_points: int | Sequence[int],
    generator: torch.Generator | None = None,
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Draw surface samples uniformly by area, as face indices and barycentric weights.

    Args:
        vertices: ``(T, V, 3)`` float, metres. Only used (detached) for the face areas of each
            frame; for a single mesh pass ``vertices[None]``.
        faces: ``(F, 3)`` long.
        num_points: samples per frame, an int (same for all frames) or ``T`` ints ``N_t``.
        generator: random source; the result is deterministic for a given generator state.
            Draws happen on the generator's device (``vertices.device`` when ``None``).

    Returns:
        ``(face_idx, bary)``: two lists of ``T`` tensors on ``vertices.device``,
        ``face_idx[t]`` ``(N_t,)`` long and ``bary[t]`` ``(N_t, 3)`` in ``vertices.dtype``
        (non-negative, rows sum to 1). Evaluate with :func:`interpolate_barycentric`.

    Raises:
        PrimocapError: bad shapes, negative counts, or a frame whose total area is zero or
            not finite (named by its index).
    """
    _check_vertices(vertices, min_ndim=3)
    if vertices.ndim != 3:
        raise PrimocapError(f"vertices must have shape (T, V, 3), got {tuple(vertices.shape)}")
    T = vertices.shape[0]
    if T == 0:
        raise PrimocapError("vertices has 0 frames (T = 0)")
    _check_faces(faces, vertices.shape[1])
    counts = _num_points_list(num_points, T)
    device, dtype = vertices.device, vertices.dtype
    faces = faces.to(device=device, dtype=torch.long)

    with torch.no_grad():
        areas = triangle_areas(vertices.detach(), faces).to(torch.float64)  # (T, F)
        totals = areas.sum(dim=1)
        for t, total in enumerate(totals.tolist()):
            if not (total > 0.0 and total < float("inf")):
                raise PrimocapError(f"frame {t}: the mesh has total area {total!r}; cannot sample its surface")
        draw_device = generator.device if generator is not None else device
        n_max = max(counts)
        if n_max > 0:
            probs = (areas / totals[:, None]).to(draw_device)
            fidx = torch.multinomial(probs, n_max, replacement=True, generator=generator)
            uv = torch.rand(T, n_max, 2, generator=generator, device=draw_device, dtype=torch.float64)
        else:
            fidx = torch.zeros(T, 0, dtype=torch.long, device=draw_device)
            uv = torch.zeros(T, 0, 2, dtype=torch.float64, device=draw_device)
        su = uv[..., 0].sqrt()
        w = uv[..., 1]
        bary = torch.stack([1.0 - su, su * (1.0 - w), su * w], dim=-1)
        fidx = fidx.to(device)
        bary = bary.to(device=device, dtype=dtype)

    return [fidx[t, :n] for t, n in enumerate(counts)], [bary[t, :n] for t, n in enumerate(counts)]


def interpolate_barycentric(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    face_idx: torch.Tensor,
    bary: torch.Tensor,
) -> torch.Tensor:
    """Evaluate surface samples ``(face_idx, bary)`` on a vertex set.

    Args:
        vertices: ``(..., V, 3)`` float, metres (e.g. ``(V, 3)`` or ``(T, V, 3)``).
        faces: ``(F, 3)`` long.
        face_idx: ``(N,)`` long, shared by every leading batch entry of ``vertices``, or
            ``(..., N)`` with the same leading dimensions as ``vertices`` (one set per frame).
        bary: ``(N, 3)`` or ``(..., N, 3)``, matching ``face_idx``.

    Returns:
        ``(..., N, 3)`` points in metres, ``sum_k bary[:, k] * vertices[faces[face_idx, k]]``;
        differentiable with respect to ``vertices`` (and ``bary``).
    """
    _check_vertices(vertices)
    _check_faces(faces, vertices.shape[-2])
    if face_idx.shape != bary.shape[:-1] or bary.shape[-1] != 3:
        raise PrimocapError(
            f"face_idx {tuple(face_idx.shape)} and bary {tuple(bary.shape)} must be (..., N) and (..., N, 3)"
        )
    faces = faces.to(device=vertices.device, dtype=torch.long)
    face_idx = face_idx.to(device=vertices.device, dtype=torch.long)
    if face_idx.numel() and (int(face_idx.min()) < 0 or int(face_idx.max()) >= faces.shape[0]):
        raise PrimocapError(f"face_idx out of range for {faces.shape[0]} faces")
    bary = bary.to(device=vertices.device, dtype=vertices.dtype)
    batch = vertices.shape[:-2]
    vid = faces[face_idx]  # (..., N, 3)
    if face_idx.ndim == 1:
        tri = vertices[..., vid, :]  # (..., N, 3 corners, 3)
        return (bary[..., None] * tri).sum(dim=-2)
    if face_idx.shape[:-1] != batch:
        raise PrimocapError(
            f"face_idx {tuple(face_idx.shape)} must be (N,) or have the batch dimensions of "
            f"vertices {tuple(vertices.shape)}"
        )
    n = face_idx.shape[-1]
    gather_idx = vid.reshape(*batch, n * 3, 1).expand(*batch, n * 3, 3)
    tri = torch.gather(vertices, -2, gather_idx).reshape(*batch, n, 3, 3)
    return (bary[..., None] * tri).sum(dim=-2)


def sample_surface(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    num_points: int | Sequence[int],
    generator: torch.Generator | None = None,
) -> list[torch.Tensor]:
    """Sample points uniformly by area on each frame's mesh surface.

    Args:
        vertices: ``(T, V, 3)`` float, metres.
        faces: ``(F, 3)`` long.
        num_points: an int or ``T`` ints ``N_t``.
        generator: random source (deterministic for a given generator state).

    Returns:
        A list of ``T`` tensors ``(N_t, 3)``, metres, differentiable with respect to
        ``vertices`` (face choice and barycentric weights fixed).
    """
    face_idx, bary = sample_surface_barycentric(vertices, faces, num_points, generator)
    return [interpolate_barycentric(vertices[t], faces, face_idx[t], bary[t]) for t in range(vertices.shape[0])]


def sample_surface_padded(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    num_points: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Like :func:`sample_surface` with the same count in every frame, stacked.

    Args:
        vertices: ``(T, V, 3)`` float, metres.
        faces: ``(F, 3)`` long.
        num_points: ``N``, one int for all frames.
        generator: random source (deterministic for a given generator state).

    Returns:
        ``(T, N, 3)`` points in metres, differentiable with respect to ``vertices``.
    """
    if isinstance(num_points, bool) or not isinstance(num_points, int):
        raise PrimocapError(f"sample_surface_padded needs one int num_points, got {type(num_points).__name__}")
    face_idx, bary = sample_surface_barycentric(vertices, faces, num_points, generator)
    return interpolate_barycentric(vertices, faces, torch.stack(face_idx), torch.stack(bary))

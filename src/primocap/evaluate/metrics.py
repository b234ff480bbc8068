"""Evaluation metrics: per-vertex and per-joint errors, and the Chamfer distance, whose one
definition lives in :mod:`primocap.geometry.chamfer` (re-exported here).

Other metrics: :func:`vertex_error` (mean per-vertex Euclidean distance, metres) and
:func:`mpjpe` (mean per-joint position error, metres), with ``*_mm`` float versions.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from primocap.errors import PrimocapError
from primocap.geometry.chamfer import chamfer_distance, chamfer_mm, nearest_neighbors_kdtree, safe_norm, to_tensor
from primocap.geometry.sampling import triangle_areas

__all__ = [
    "nearest_neighbors_kdtree",
    "chamfer_distance",
    "chamfer_mm",
    "vertex_error",
    "vertex_error_mm",
    "mpjpe",
    "mpjpe_mm",
]


def _check_pair(pred: Any, gt: Any, what: str, letter: str) -> tuple[torch.Tensor, torch.Tensor]:
    p, g = to_tensor(pred, "pred"), to_tensor(gt, "gt")
    if p.shape != g.shape or p.ndim < 2 or p.shape[-1] != 3:
        raise PrimocapError(
            f"{what}: pred and gt must have the same shape (T, {letter}, 3), "
            f"got pred {tuple(p.shape)} and gt {tuple(g.shape)}"
        )
    if p.shape[-2] == 0:
        raise PrimocapError(f"{what}: 0 entries along dim -2 (shape {tuple(p.shape)})")
    if p.device != g.device:
        raise PrimocapError(f"{what}: pred is on {p.device} but gt is on {g.device}")
    dtype = torch.promote_types(p.dtype, g.dtype)
    return p.to(dtype), g.to(dtype)


def vertex_error(pred: Any, gt: Any, reduction: str = "mean") -> torch.Tensor:
    """Mean per-vertex Euclidean distance (metres, not squared), vertices in correspondence.

    Args:
        pred: ``(T, V, 3)`` (any leading dims ``(..., V, 3)``), metres.
        gt: same shape as ``pred``.
        reduction: ``"mean"`` -> scalar mean over frames and vertices; ``"none"`` -> ``(T,)``
            per-frame mean over vertices.

    Returns:
        Tensor in metres, differentiable with respect to both inputs.
    """
    if reduction not in ("mean", "none"):
        raise PrimocapError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    p, g = _check_pair(pred, gt, "vertex_error", "V")
    d = safe_norm(p - g).mean(dim=-1)
    return d.mean() if reduction == "mean" else d


def vertex_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area (m^2) attributed to each vertex: a third of each adjacent triangle's area.

    Args:
        vertices: ``(..., V, 3)`` metres; faces: ``(F, 3)`` vertex indices.
    Returns:
        ``(..., V)``; sums to the mesh's surface area.
    """
    faces = torch.as_tensor(faces, dtype=torch.long, device=vertices.device)
    area = triangle_areas(vertices, faces)  # (..., F)
    out = torch.zeros(*vertices.shape[:-1], dtype=vertices.dtype, device=vertices.device)
    share = (area / 3).unsqueeze(-1).expand(*area.shape, 3).reshape(*area.shape[:-1], -1)
    return out.index_add_(out.dim() - 1, faces.reshape(-1), share)


def area_vertex_error(pred: Any, gt: Any, faces: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Per-vertex Euclidean error (metres) averaged with each vertex's surface area on ``gt`` as
    weight: the mean distance over the body *surface*, so that a mesh's dense regions (Anny's
    fingers and face hold more than half of its vertices) do not dominate.

    Args:
        pred, gt: ``(T, V, 3)`` (or ``(..., V, 3)``) metres, vertices in correspondence;
        faces: ``(F, 3)``.
        reduction: ``"mean"`` -> scalar over frames; ``"none"`` -> ``(T,)``.
    """
    if reduction not in ("mean", "none"):
        raise PrimocapError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    p, g = _check_pair(pred, gt, "area_vertex_error", "V")
    w = vertex_areas(g.detach(), faces)
    d = (safe_norm(p - g) * w).sum(-1) / w.sum(-1).clamp_min(1e-12)
    return d.mean() if reduction == "mean" else d


def area_vertex_error_mm(pred: Any, gt: Any, faces: torch.Tensor, per_frame: bool = False) -> float | np.ndarray:
    """:func:`area_vertex_error` in millimetres, no gradients."""
    with torch.no_grad():
        d = area_vertex_error(pred, gt, faces, reduction="none")
    mm = d.detach().cpu().double().numpy() * 1000.0
    return mm if per_frame else float(mm.mean())


def mpjpe(
    pred: Any,
    gt: Any,
    joints: Sequence[int] | torch.Tensor | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Mean per-joint position error (Euclidean, metres, no alignment applied).

    Args:
        pred: ``(T, J, 3)`` joint positions (any leading dims ``(..., J, 3)``), metres.
        gt: same shape as ``pred``.
        joints: optional subset of joint indices (``(K,)`` ints) or a ``(J,)`` bool mask;
            default all joints.
        reduction: ``"mean"`` -> scalar; ``"none"`` -> ``(T,)`` per-frame mean over joints.

    Returns:
        Tensor in metres, differentiable with respect to both inputs.
    """
    if reduction not in ("mean", "none"):
        raise PrimocapError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    p, g = _check_pair(pred, gt, "mpjpe", "J")
    if joints is not None:
        J = p.shape[-2]
        sel = torch.as_tensor(joints, device=p.device)
        if sel.dtype == torch.bool:
            if sel.shape != (J,):
                raise PrimocapError(f"mpjpe: bool joint mask must have shape ({J},), got {tuple(sel.shape)}")
            sel = sel.nonzero().reshape(-1)
        else:
            sel = sel.reshape(-1).long()
        if sel.numel() == 0:
            raise PrimocapError("mpjpe: joints selects no joint")
        if int(sel.min()) < 0 or int(sel.max()) >= J:
            raise PrimocapError(f"mpjpe: joint indices must be in [0, {J}), got {sel.tolist()}")
        p, g = p[..., sel, :], g[..., sel, :]
    d = safe_norm(p - g).mean(dim=-1)
    return d.mean() if reduction == "mean" else d


def vertex_error_mm(pred: Any, gt: Any, per_frame: bool = False) -> float | np.ndarray:
    """:func:`vertex_error` in millimetres, no gradients: a float, or ``(T,)`` array per frame."""
    with torch.no_grad():
        d = vertex_error(pred, gt, reduction="none")
    mm = d.detach().cpu().double().numpy() * 1000.0
    return mm if per_frame else float(mm.mean())


def mpjpe_mm(
    pred: Any, gt: Any, joints: Sequence[int] | torch.Tensor | None = None, per_frame: bool = False
) -> float | np.ndarray:
    """:func:`mpjpe` in millimetres, no gradients: a float, or ``(T,)`` array per frame."""
    with torch.no_grad():
        d = mpjpe(pred, gt, joints=joints, reduction="none")
    mm = d.detach().cpu().double().numpy() * 1000.0
    return mm if per_frame else float(mm.mean())

"""Rotation representations: the one place where primocap's conventions are written down.

- Rotation matrices are ``(..., 3, 3)`` and act on column vectors (``x' = R @ x``).
- **6D** (Zhou et al. 2019) is the first two *columns* of the matrix, concatenated:
  ``r6 = [R[:, 0], R[:, 1]]`` of shape ``(..., 6)``. Decoding is Gram-Schmidt on those two
  columns; the third column is their cross product. (pytorch3d keeps rows instead; VPoser,
  like us, keeps columns.)
- Axis-angle (rotation vector) is ``(..., 3)``, angle in radians = norm (AMASS ``poses``).
- Quaternions, where used, are XYZW (roma's convention).
- Euler angles are intrinsic, in the order the letters are written (BVH: ``Zrotation
  Xrotation Yrotation`` means ``R = Rz @ Rx @ Ry``), degrees at the file boundary.

All functions accept any leading batch dimensions.
"""

from __future__ import annotations

import roma
import torch


def rotmat_to_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 6): first column then second column."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def sixd_to_rotmat(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns.

    Any two non-parallel 3-vectors give a valid rotation; a 6D vector that is already the
    first two columns of a rotation is returned exactly (up to round-off).
    """
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_angle_to_rotmat(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors (radians) -> (..., 3, 3); exact and differentiable at 0."""
    return roma.rotvec_to_rotmat(v)


def rotmat_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) rotation vectors with angle in [0, pi]."""
    return roma.rotmat_to_rotvec(R)


def euler_to_rotmat(angles_deg: torch.Tensor, order: str) -> torch.Tensor:
    """Intrinsic Euler angles in degrees, ``(..., k)`` in the order of ``order`` (e.g. "ZXY")
    -> (..., 3, 3) with ``R = R_order[0] @ R_order[1] @ ...`` (the BVH convention)."""
    if angles_deg.shape[-1] != len(order):
        raise ValueError(f"{angles_deg.shape[-1]} angles for Euler order {order!r}")
    a = torch.deg2rad(angles_deg)
    R = torch.eye(3, dtype=a.dtype, device=a.device).expand(*a.shape[:-1], 3, 3)
    for i, axis in enumerate(order.upper()):
        R = R @ _axis_rotation(a[..., i], axis)
    return R


def _axis_rotation(angle: torch.Tensor, axis: str) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    if axis == "X":
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == "Y":
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    elif axis == "Z":
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    else:
        raise ValueError(f"unknown rotation axis {axis!r}")
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def rotation_between(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Smallest rotation taking direction ``a`` to direction ``b``: (..., 3), (..., 3) -> (..., 3, 3).

    Antiparallel inputs give a half turn about an axis orthogonal to ``a``.
    """
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(eps)
    b = b / b.norm(dim=-1, keepdim=True).clamp_min(eps)
    axis = torch.linalg.cross(a, b, dim=-1)
    s = axis.norm(dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(s, c)
    # orthogonal fallback axis for antiparallel vectors
    helper = torch.where(
        a[..., :1].abs() < 0.9,
        torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a),
        torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a),
    )
    fallback = torch.linalg.cross(a, helper, dim=-1)
    fallback = fallback / fallback.norm(dim=-1, keepdim=True).clamp_min(eps)
    axis = torch.where(s > 1e-7, axis / s.clamp_min(eps), fallback)
    return axis_angle_to_rotmat(axis * angle)


def slerp_rotmat(R0: torch.Tensor, R1: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Spherical interpolation between rotation matrices, (..., 3, 3) x2 and weight (...,) in [0, 1]."""
    rel = rotmat_to_axis_angle(R0.transpose(-1, -2) @ R1)
    return R0 @ axis_angle_to_rotmat(rel * w[..., None])


def rotation_z(angle: torch.Tensor) -> torch.Tensor:
    """(...,) angles (radians) -> (..., 3, 3) rotations about the vertical (+z) axis."""
    c, s = torch.cos(angle), torch.sin(angle)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(*angle.shape, 3, 3)


def mirror_x(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations as seen in the mirror x = 0 (the body's sagittal plane: a body at
    rest has its left side at +x): ``M @ R @ M`` with ``M = diag(-1, 1, 1)``. A left joint's
    rotation mirrored is its right twin's in the mirrored pose."""
    m = torch.tensor([-1.0, 1.0, 1.0], dtype=R.dtype, device=R.device)
    return R * m[:, None] * m[None, :]


def turn_about_z(x: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Points or vectors (B, ..., 3) turned about the vertical by ``angle`` (B,) radians, one angle
    per leading index: x @ rotation_z(angle)^T."""
    Rt = rotation_z(angle).transpose(-1, -2)
    if x.dim() == 2:
        return (x[:, None] @ Rt)[:, 0]
    return x @ Rt.reshape(Rt.shape[0], *([1] * (x.dim() - 3)), 3, 3)


def rotation_angle(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) x2 -> (...,) the geodesic angle between two rotations (radians)."""
    cos = ((Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.arccos(cos.clamp(-1, 1))


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angles (radians, broadcast) -> their absolute difference on the circle, in [0, pi]."""
    d = (a - b).remainder(2 * torch.pi)
    return torch.minimum(d, 2 * torch.pi - d)


def heading(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (...,) heading: the angle of the rotation's twist about +z (radians).

    For ``R = rotation_z(a) @ X`` with X a swing about a horizontal axis, this is ``a``:
    ``atan2(R10 - R01, R00 + R11)``.
    """
    return torch.atan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1])


def window_heading(R_root: torch.Tensor, min_resultant: float = 0.2) -> torch.Tensor:
    """(n, 3, 3) root rotations of one window -> () its heading (radians): the circular mean of
    the per-frame headings, or the first frame's where they cancel (a turn on the spot)."""
    h = heading(R_root)
    c, s = torch.cos(h).mean(), torch.sin(h).mean()
    if float(torch.hypot(c, s)) < min_resultant:
        return h[0]
    return torch.atan2(s, c)

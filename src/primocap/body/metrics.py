"""Joint-position errors between two motions of one body, split into their parts.

Shapes: B windows, n frames, J modelled joints (the body's ``modelled_indices``, root first),
Ja all joints, S shape dims. Rotations are 6D (:mod:`primocap.geometry.rotations`),
translations in metres. Unmodelled joints stay at rest on both sides.

- ``mpjpe_mm``: mean per-joint position error over all joints (global: root included);
- ``local_mm``: the same with the ground-truth root rotation and translation put back, so only
  the joint angles count;
- ``root_mm``: root-joint position error; ``root_deg``: geodesic root-orientation error.
"""

from __future__ import annotations

import torch

from primocap.body.base import forward_kinematics
from primocap.geometry.rotations import rotation_angle, sixd_to_rotmat


def full_rotations(pose6d: torch.Tensor, modelled: list[int], num_joints: int) -> torch.Tensor:
    """(..., J, 6) modelled joints -> (..., Ja, 3, 3) with the unmodelled joints at identity."""
    R = sixd_to_rotmat(pose6d)
    out = torch.eye(3, dtype=R.dtype, device=R.device).expand(*R.shape[:-3], num_joints, 3, 3).clone()
    out[..., modelled, :, :] = R
    return out


def posed_joints(body, pose6d: torch.Tensor, trans: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """pose6d (B, n, J, 6), trans (B, n, 3) metres, beta (B, S) -> joints (B, n, Ja, 3) metres,
    by forward kinematics of the body's rest joints (no skinning: cheap on every frame)."""
    B, n = pose6d.shape[:2]
    R = full_rotations(pose6d.reshape(B * n, *pose6d.shape[2:]), body.modelled_indices, body.num_joints)
    rest = body.rest_joints(beta.to(R.dtype))[:, None].expand(B, n, -1, -1).reshape(B * n, -1, 3)
    joints, _ = forward_kinematics(body.parents, R, rest, trans.reshape(B * n, 3).to(R.dtype))
    return joints.reshape(B, n, -1, 3)


@torch.no_grad()
def posed_surface(body, shape, rotations, trans, chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """Vertices (T, V, 3) and joints (T, Ja, 3) in float32 of the body ``shape`` (S,) posed by
    ``rotations`` (T, Ja, 3, 3) and ``trans`` (T, 3) metres (tensors or arrays), ``chunk`` frames
    at a time and without gradients, so that long motions fit in memory."""
    sh = torch.as_tensor(shape)[None]
    R, T = torch.as_tensor(rotations), torch.as_tensor(trans)
    vs, js = [], []
    for a in range(0, len(R), chunk):
        o = body(sh, R[a : a + chunk], T[a : a + chunk])
        vs.append(o.vertices.float())
        js.append(o.joints.float())
    return torch.cat(vs), torch.cat(js)


@torch.no_grad()
def motion_errors(body, pred6d, pred_trans, gt6d, gt_trans, beta) -> dict[str, float]:
    """Errors of a predicted motion against the ground truth (shapes as :func:`posed_joints`)."""
    if body.modelled_indices[0] != 0:
        raise ValueError("the root must be a modelled joint")
    pred6d, gt6d = pred6d.float(), gt6d.float()
    jp = posed_joints(body, pred6d, pred_trans.float(), beta)
    jg = posed_joints(body, gt6d, gt_trans.float(), beta)
    local6d = torch.cat([gt6d[..., :1, :], pred6d[..., 1:, :]], dim=-2)
    jl = posed_joints(body, local6d, gt_trans.float(), beta)
    root_angle = rotation_angle(sixd_to_rotmat(pred6d[..., 0, :]), sixd_to_rotmat(gt6d[..., 0, :]))
    return {
        "mpjpe_mm": float((jp - jg).norm(dim=-1).mean() * 1000),
        "local_mm": float((jl - jg).norm(dim=-1).mean() * 1000),
        "root_mm": float((jp[..., 0, :] - jg[..., 0, :]).norm(dim=-1).mean() * 1000),
        "root_deg": float(torch.rad2deg(root_angle).mean()),
    }

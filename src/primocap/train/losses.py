"""Stage-1 losses, paper eqs. (2)-(4)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

from primocap.body.metrics import posed_joints
from primocap.model.prior import Decoded, kl_standard_normal


@dataclass(frozen=True)
class LossWeights:
    """Weights of L = L_global + L_segment + lambda_KL L_KL + lambda_reg L_reg."""

    trans: float = 1.0
    """Weight of the translation part of the parametric reconstruction."""
    root: float = 0.0
    """Extra weight of the root rotation's part of the parametric reconstruction (its 6D squared
    error, beside the mean over all joints that ``rec_pose`` already holds); 0: off."""
    joints: float = 1.0
    """lambda_3D on joints: squared joint-position error (m^2, forward kinematics) on every frame."""
    local_joints: float = 0.0
    """The same error with the true root rotation and translation put back (the decoded joint
    angles alone: the "local" MPJPE of the evaluation), on every frame; 0: off."""
    vertex: float = 10.0
    """lambda_3D: per-vertex squared error (m^2) on the decimated mesh, on ``vertex_frames`` random frames."""
    segment: float = 1.0
    kl: float = 1e-4
    """lambda_KL (after annealing)."""
    kl_anneal_steps: int = 2000
    """Linear KL warm-up from 0 over this many steps (0: none)."""
    reg: float = 1.0
    """lambda_reg on sum_i (d_i - 1/m)^2."""


def prior_losses(
    dec: Decoded,
    mu,
    logvar,
    pose6d,
    trans,
    w: LossWeights,
    step: int,
    vertex_term=None,
    joint_term=None,
    local_term=None,
) -> dict[str, torch.Tensor]:
    """All terms (each a scalar), their weighted ``total`` and ``weighted``, the weighted terms.

    Args:
        dec: decoder output at the input timestamps; pose6d (B, n, J, 6), trans (B, n, 3) ground truth.
        vertex_term, joint_term, local_term: optional precomputed squared position errors
            (scalars, m^2; weights ``vertex``, ``joints``, ``local_joints``).
    """
    m = dec.durations.shape[1]
    rec_pose = (dec.pose6d - pose6d).pow(2).mean()
    rec_root = (dec.pose6d[..., 0, :] - pose6d[..., 0, :]).pow(2).mean()
    rec_trans = (dec.trans - trans).pow(2).mean()
    seg_err = (dec.seg_pose6d - pose6d[:, None]).pow(2).mean((-1, -2)) + w.trans * (dec.seg_trans - trans[:, None]).pow(
        2
    ).mean(-1)
    segment = (dec.masks * seg_err).sum(1).mean() / m  # mean over all m (masks of primitives not decoded: ~0)
    kl = kl_standard_normal(mu, logvar)
    reg = (dec.durations - 1.0 / m).pow(2).sum(-1).mean()
    anneal = min(1.0, step / w.kl_anneal_steps) if w.kl_anneal_steps > 0 else 1.0
    out = {"rec_pose": rec_pose, "rec_root": rec_root, "rec_trans": rec_trans, "segment": segment, "kl": kl, "reg": reg}
    weighted = {
        "rec_pose": rec_pose,
        "rec_trans": w.trans * rec_trans,
        "segment": w.segment * segment,
        "kl": anneal * w.kl * kl,
        "reg": w.reg * reg,
    }
    if w.root:
        weighted["rec_root"] = w.root * rec_root
    if vertex_term is not None:
        out["vertex"] = vertex_term
        weighted["vertex"] = w.vertex * vertex_term
    if joint_term is not None:
        out["joints"] = joint_term
        weighted["joints"] = w.joints * joint_term
    if local_term is not None:
        out["local_joints"] = local_term
        weighted["local_joints"] = w.local_joints * local_term
    out["total"] = sum(weighted.values())
    return out, weighted


def joint_loss(body, dec: Decoded, batch, norm, local: bool = False) -> torch.Tensor:
    """Mean squared joint-position error (m^2, summed over xyz) of the decoded motion ``dec``
    against the batch's (a :class:`~primocap.train.data.Batch`, translations in ``norm``'s units)
    on every frame; ``local``: with the batch's root rotation and translation in the decoded
    motion's place (the decoded joint angles alone)."""
    with torch.no_grad():
        gt = posed_joints(body, batch.pose6d, batch.trans * norm.trans_scale, batch.beta)
    if local:
        pose6d = torch.cat([batch.pose6d[..., :1, :], dec.pose6d[..., 1:, :]], dim=-2)
        pred = posed_joints(body, pose6d, batch.trans * norm.trans_scale, batch.beta)
    else:
        pred = posed_joints(body, dec.pose6d, dec.trans * norm.trans_scale, batch.beta)
    return (pred - gt).pow(2).sum(-1).mean()


def decoded_float(dec: Decoded) -> Decoded:
    """``dec`` with every field in float32 (a decoder's output under bf16 autocast)."""
    return replace(dec, **{f.name: getattr(dec, f.name).float() for f in fields(dec)})

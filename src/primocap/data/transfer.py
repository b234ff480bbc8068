"""Motion transfer between body models (e.g. AMASS on SMPL-H -> Anny, to train a prior on AMASS).

A motion on a source body is written as an in-memory BVH skeleton (the source body's rest
joints as OFFSETs, its local rotations as ZXY Euler channels, the root position as position
channels) and retargeted with the same code as any BVH file
(:func:`primocap.data.retarget.retarget_bvh`), the source body's semantic joint labels serving
as the joint map. Units are metres and the up axis is detected from the pose, so Y-up SMPL
motions and Z-up Anny motions transfer alike.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from primocap.data.bvh import Bvh
from primocap.data.motion import Motion
from primocap.errors import PrimocapError

ROOT_CHANNELS = ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
JOINT_CHANNELS = ["Zrotation", "Xrotation", "Yrotation"]


def motion_as_bvh(motion: Motion, body) -> Bvh:
    """``motion`` (on ``body``) as a parsed BVH: joint names, OFFSETs (metres) and channels.

    The BVH's local rotations equal the motion's (world-aligned rest axes, identity rest pose),
    so its forward kinematics reproduce the body's joint positions.
    """
    if motion.body_id != body.body_id or list(motion.joint_names) != list(body.joint_names):
        raise PrimocapError(f"motion is on {motion.body_id}, not on the source body {body.body_id}", motion.source)
    from scipy.spatial.transform import Rotation

    parents = list(body.parents)
    with torch.no_grad():
        rest = body.rest_joints(torch.as_tensor(motion.shape, dtype=torch.float32)[None])[0].double().numpy()
    offsets = np.stack([rest[j] - (rest[p] if p >= 0 else 0.0) for j, p in enumerate(parents)])
    T, J = motion.num_frames, len(parents)
    R = motion.rotations.astype(np.float64).reshape(-1, 3, 3)
    with warnings.catch_warnings():  # at gimbal lock scipy picks one of the equivalent angle sets
        warnings.filterwarnings("ignore", message="Gimbal lock")
        eul = Rotation.from_matrix(R).as_euler("ZXY", degrees=True).reshape(T, J, 3)
    root = rest[0] + motion.trans.astype(np.float64)  # trans moves the root from its rest position
    cols = [root] + [eul[:, j] for j in range(J)]
    channels = [ROOT_CHANNELS] + [JOINT_CHANNELS] * (J - 1)
    dt = float(np.median(np.diff(motion.timestamps))) if T > 1 else 1.0 / 30
    return Bvh(
        path=motion.source or "<motion>",
        names=list(body.joint_names),
        parents=parents,
        offsets=offsets,
        channels=[list(c) for c in channels],
        end_sites={},
        frame_time=dt,
        motion=np.concatenate(cols, axis=1),
    )


def transfer_motion(motion: Motion, source_body, target_body, licence: str | None = None) -> Motion:
    """Retarget ``motion`` from ``source_body`` onto ``target_body`` (keeping its timestamps)."""
    from dataclasses import replace

    from primocap.data.jointmaps import SEMANTIC_LABELS
    from primocap.data.retarget import retarget_bvh

    bvh = motion_as_bvh(motion, source_body)
    labels = {k: v for k, v in source_body.semantic.items() if v in SEMANTIC_LABELS}  # fingers etc. are not transferred
    out = retarget_bvh(
        bvh, target_body, joint_map=labels, units="m", licence=licence if licence is not None else motion.licence
    )
    return replace(out, timestamps=motion.timestamps.copy(), source=f"{motion.source} (from {source_body.body_id})")

"""Export a motion (capture result) to animation and mesh formats: glb, bvh, npz-amass, ply."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from primocap.data.motion import Motion
from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path, save_npz_atomic

FORMATS = ("glb", "bvh", "npz-amass", "ply")


def _rig(body, motion: Motion):
    sh = torch.as_tensor(motion.shape)[None]
    R, T, _ = motion.torch()
    with torch.no_grad():
        rest = body.rest_model(sh) if hasattr(body, "rest_model") else None
        rest_j = body.rest_joints(sh)[0].numpy()
        rest_v = rest["rest_vertices"][0].float().numpy() if rest is not None else body.rest_vertices(sh)[0].numpy()
    root = rest_j[0][None] + motion.trans
    return rest_v, rest_j, root


def export_motion(motion: Motion, body, fmt: str, out: str | Path, force: bool = False) -> Path:
    """Write ``motion`` (on ``body``, full resolution for meshes) as ``fmt`` to ``out``."""
    out = Path(out)
    if fmt not in FORMATS:
        raise PrimocapError(f"unknown export format {fmt!r}; choose from {', '.join(FORMATS)}")
    if out.exists() and not force:
        raise PrimocapError("output exists; pass --force to overwrite it", out)
    if motion.body_id != body.body_id or motion.joint_names != body.joint_names:
        raise PrimocapError(
            f"motion ({motion.body_id}, {len(motion.joint_names)} joints) does not match body {body.body_id} "
            f"({body.num_joints} joints)",
            motion.source or None,
        )
    if fmt == "npz-amass":
        return save_npz_atomic(
            out,
            force=True,
            poses=motion.axis_angle(),
            trans=motion.trans,
            betas=motion.shape,
            mocap_framerate=np.array(_fps(motion)),
            gender=np.array("neutral"),
            body_model=np.array(motion.body_id),
            joint_names=np.array(motion.joint_names),
            timestamps=motion.timestamps,
            licence=np.array(motion.licence),
        )
    rest_v, rest_j, root = _rig(body, motion)
    if fmt == "bvh":
        from primocap.io.gltf import write_bvh

        return write_bvh(
            out, body.joint_names, body.parents, rest_j, motion.timestamps, motion.rotations, root, force=True
        )
    if fmt == "glb":
        from primocap.io.gltf import write_glb

        if not hasattr(body, "skinning"):
            raise PrimocapError(f"glb export needs skinning weights, which {body.body_id} does not expose")
        si, sw = body.skinning()
        return write_glb(
            out,
            rest_v,
            body.faces().numpy(),
            body.joint_names,
            body.parents,
            rest_j,
            si.numpy(),
            sw.numpy(),
            motion.timestamps,
            motion.rotations,
            root,
            force=True,
        )
    from primocap.io.ply import write_ply

    R, T, sh = motion.torch()
    faces = body.faces().numpy()
    with atomic_path(out, force=True) as tmp:
        tmp.mkdir()
        with torch.no_grad():
            for a in range(0, len(R), 32):
                V = body(sh[None], R[a : a + 32], T[a : a + 32]).vertices.numpy()
                for k, v in enumerate(V):
                    write_ply(tmp / f"frame_{a + k:05d}.ply", v, faces)
        (tmp / "timestamps.txt").write_text("".join(f"{t:.6f}\n" for t in motion.timestamps))
    return out


def _fps(m: Motion) -> float:
    return float(1.0 / np.median(np.diff(m.timestamps))) if m.num_frames > 1 else 30.0

"""One entry point for a motion file of any supported kind (BVH, AMASS npz, primocap npz)."""

from __future__ import annotations

from pathlib import Path

from primocap.errors import PrimocapError


def load_motion_any(path: Path, body, joint_map=None, units="auto", up="auto", drop_calibration: bool = True):
    """A Motion from a BVH (retargeted onto ``body``; ``drop_calibration``: see
    :func:`primocap.data.retarget.retarget_bvh`), an AMASS npz or a primocap motion/result npz."""
    from primocap.data.motion import Motion, load_npz

    path = Path(path)
    if not path.exists():
        raise PrimocapError("file not found", path)
    if path.suffix.lower() == ".bvh":
        from primocap.data.bvh import read_bvh
        from primocap.data.prepare import licence_for
        from primocap.data.retarget import retarget_bvh

        return retarget_bvh(
            read_bvh(path),
            body,
            joint_map=joint_map,
            units=units,
            up=up,
            licence=licence_for(path.name),
            drop_calibration=drop_calibration,
        )
    if path.suffix.lower() == ".npz":
        with load_npz(path) as d:
            if "rotations" in d and "body_model" in d:
                m = Motion.from_npz(d, str(path))
                if m.body_id != body.body_id or m.joint_names != body.joint_names:
                    raise PrimocapError(
                        f"motion is on body model {m.body_id} ({len(m.joint_names)} joints), not {body.body_id}", path
                    )
                return m
            if "poses" in d and "trans" in d:
                from primocap.data.amass import amass_motion

                return amass_motion(path, body)
        raise PrimocapError("npz is neither a primocap motion nor an AMASS file (no rotations/poses)", path)
    raise PrimocapError("unsupported motion file (expected .bvh or .npz)", path)

"""Read AMASS motion clips (``.npz``) into validated arrays.

AMASS stores, per clip: ``poses (T, 3 J)`` axis-angle local rotations in SMPL's joint order
(J = 52 for SMPL-H, 156 columns; 55 for SMPL-X, 165; 24 for SMPL, 72), ``trans (T, 3)`` metres,
``betas (S,)`` (16 for SMPL-H), the frame rate as ``mocap_framerate`` (SMPL-H releases) or
``mocap_frame_rate`` (SMPL-X releases) and ``gender`` (a numpy string array).

AMASS is Z-up: the root orientation ``poses[:, :3]`` already contains the turn from SMPL's
Y-up template to the Z-up world, so these rotations drive :class:`primocap.body.smpl.SMPLBody`
unchanged and the result is in primocap's world frame.

Files are always opened with ``np.load(allow_pickle=False)``: an ``.npz`` can then only yield
plain arrays, never run code.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from primocap.errors import PrimocapError
from primocap.geometry.rotations import axis_angle_to_rotmat

KIND_BY_POSE_WIDTH = {72: "smpl", 156: "smplh", 165: "smplx"}
FPS_KEYS = ("mocap_framerate", "mocap_frame_rate")


@dataclass
class AmassClip:
    """One AMASS clip.

    Attributes:
        timestamps: (T,) float64 seconds, ``arange(T) / fps``.
        rotations: (T, J, 3, 3) float32 local joint rotations (SMPL convention).
        trans: (T, 3) float32 root translation, metres.
        betas: (S,) float32 shape coefficients.
        gender: ``"male"``, ``"female"``, ``"neutral"``, ... as stored.
        fps: frames per second.
        path: the file read.
        kind: ``"smpl"``, ``"smplh"`` or ``"smplx"``, from the pose width.
    """

    timestamps: torch.Tensor
    rotations: torch.Tensor
    trans: torch.Tensor
    betas: torch.Tensor
    gender: str
    fps: float
    path: str
    kind: str

    @property
    def num_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def num_joints(self) -> int:
        return self.rotations.shape[1]

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps


def _decode_gender(g: np.ndarray, path) -> str:
    if g.dtype.kind not in "US" or g.size != 1:
        raise PrimocapError(f"'gender' must be one string, got dtype {g.dtype} shape {g.shape}", path=path)
    v = g.reshape(()).item()
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    v = v.strip().lower()
    if not v:
        raise PrimocapError("'gender' is empty", path=path)
    return v


def read_amass_arrays(path: str | Path) -> dict:
    """Read and validate the arrays of an AMASS clip.

    Returns a dict with ``poses (T, 3J)`` float64, ``trans (T, 3)`` float64, ``betas (S,)``
    float64, ``fps`` (float), ``gender`` (str) and ``kind`` (str). Raises PrimocapError (naming
    the file) on a missing or corrupt file, missing keys, inconsistent lengths, non-finite
    values or a non-positive frame rate.
    """
    path = Path(path)
    if not path.is_file():
        raise PrimocapError("AMASS file not found" if not path.exists() else "not a file", path=path)
    try:
        src = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise PrimocapError(f"not a readable .npz archive ({type(e).__name__}: {e})", path=path) from e
    if not isinstance(src, np.lib.npyio.NpzFile):
        raise PrimocapError("expected an .npz archive (AMASS clip), got a single .npy array", path=path)
    with src:
        keys = set(src.files)
        fps_key = next((k for k in FPS_KEYS if k in keys), None)
        missing = [k for k in ("poses", "trans", "betas", "gender") if k not in keys]
        if fps_key is None:
            missing.append(" or ".join(FPS_KEYS))
        if missing:
            hint = None
            if "poses" not in keys and "betas" in keys:
                hint = "this looks like an AMASS shape.npz, not a motion clip"
            raise PrimocapError(f"missing keys {missing} (has {sorted(keys)})", path=path, hint=hint)

        def get(k):
            try:
                return src[k]
            except ValueError as e:  # an object array needs pickle: refused
                raise PrimocapError(f"key {k!r} is not a plain array ({e})", path=path) from e
            except Exception as e:  # noqa: BLE001 - corrupt member (bad CRC, truncated)
                raise PrimocapError(f"cannot read key {k!r} ({type(e).__name__}: {e})", path=path) from e

        poses, trans, betas, fps_arr, gender = (get(k) for k in ("poses", "trans", "betas", fps_key, "gender"))

    for k, a in (("poses", poses), ("trans", trans), ("betas", betas), (fps_key, fps_arr)):
        if a.dtype.kind not in "fiu":
            raise PrimocapError(f"{k!r} must be numeric, got dtype {a.dtype}", path=path)
    if poses.ndim != 2 or poses.shape[1] not in KIND_BY_POSE_WIDTH:
        raise PrimocapError(
            f"'poses' must be (T, 72 | 156 | 165) (SMPL / SMPL-H / SMPL-X axis-angle), got {poses.shape}", path=path
        )
    T = poses.shape[0]
    if T == 0:
        raise PrimocapError("the clip has no frames", path=path)
    if trans.shape != (T, 3):
        raise PrimocapError(f"'trans' must be ({T}, 3) to match 'poses', got {trans.shape}", path=path)
    if betas.ndim != 1 or betas.size == 0:
        raise PrimocapError(f"'betas' must be (S,), got {betas.shape}", path=path)
    if fps_arr.size != 1:
        raise PrimocapError(f"{fps_key!r} must be a scalar, got shape {fps_arr.shape}", path=path)
    fps = float(fps_arr.reshape(()))
    if not np.isfinite(fps) or fps <= 0:
        raise PrimocapError(f"{fps_key!r} must be a positive frame rate, got {fps}", path=path)
    for k, a in (("poses", poses), ("trans", trans), ("betas", betas)):
        bad = ~np.isfinite(a)
        if bad.any():
            where = np.argwhere(bad)[0]
            at = f" (first at frame {where[0]})" if k != "betas" else ""
            raise PrimocapError(f"{k!r} has {int(bad.sum())} NaN or infinite values{at}", path=path)
    return {
        "poses": poses.astype(np.float64),
        "trans": trans.astype(np.float64),
        "betas": betas.astype(np.float64),
        "fps": fps,
        "gender": _decode_gender(gender, path),
        "kind": KIND_BY_POSE_WIDTH[poses.shape[1]],
    }


def read_amass_npz(path: str | Path) -> AmassClip:
    """Read an AMASS clip: validated arrays (see :func:`read_amass_arrays`) as an :class:`AmassClip`."""
    a = read_amass_arrays(path)
    T = a["poses"].shape[0]
    aa = torch.from_numpy(a["poses"]).reshape(T, -1, 3)
    return AmassClip(
        timestamps=torch.arange(T, dtype=torch.float64) / a["fps"],
        rotations=axis_angle_to_rotmat(aa).to(torch.float32),
        trans=torch.from_numpy(a["trans"]).to(torch.float32),
        betas=torch.from_numpy(a["betas"]).to(torch.float32),
        gender=a["gender"],
        fps=a["fps"],
        path=str(path),
        kind=a["kind"],
    )


def amass_motion(path: Path, body):
    """An AMASS npz as a Motion on the SMPL-family ``body`` it was fitted with."""
    from primocap.data.motion import Motion

    if not body.body_id.startswith("smpl"):
        raise PrimocapError(
            "AMASS files hold SMPL-family parameters: pass --body smplh (or smpl/smplx) --body-path MODEL", path
        )
    clip = read_amass_npz(path)
    if clip.num_joints != body.num_joints:
        raise PrimocapError(f"{clip.num_joints} joints in the file but {body.num_joints} in {body.body_id}", path)
    shape = clip.betas[: body.shape_dim]
    if len(shape) < body.shape_dim:
        shape = np.pad(shape, (0, body.shape_dim - len(shape)))
    return Motion(
        clip.timestamps,
        clip.rotations,
        clip.trans,
        shape,
        body.body_id,
        body.joint_names,
        str(path),
        "AMASS (see its licence)",
    )

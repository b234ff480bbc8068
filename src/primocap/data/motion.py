"""The :class:`Motion` record: a body-model motion sampled at (possibly irregular) timestamps.

Stored as ``.npz`` without pickled objects (strings are numpy unicode arrays):
``timestamps (T,)`` seconds, ``rotations (T, J, 3, 3)`` local joint rotations (primocap's
convention, see :mod:`primocap.body.base`), ``trans (T, 3)`` metres, ``shape (S,)``,
``body_model`` id, ``joint_names (J,)``, ``source``, ``licence``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from primocap.errors import PrimocapError
from primocap.geometry.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle
from primocap.io.atomic import save_npz_atomic


@dataclass
class Motion:
    """A motion on a given body model.

    Attributes:
        timestamps: (T,) seconds, strictly increasing (irregular allowed).
        rotations: (T, J, 3, 3) float32 local rotations in the body model's joint order.
        trans: (T, 3) float32 root translation, metres.
        shape: (S,) float32 body-shape parameters of that body model.
        body_id: body-model identifier (e.g. ``"anny-cmu_mb"``).
        joint_names: the J joint names.
        source: where the motion comes from (file path and what was done to it).
        licence: licence tag of the source data (e.g. ``"CC-BY-NC-4.0 (Bandai Namco Research Inc.)"``).
    """

    timestamps: np.ndarray
    rotations: np.ndarray
    trans: np.ndarray
    shape: np.ndarray
    body_id: str
    joint_names: list[str]
    source: str = ""
    licence: str = "unknown"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        self.rotations = np.asarray(self.rotations, dtype=np.float32)
        self.trans = np.asarray(self.trans, dtype=np.float32)
        self.shape = np.asarray(self.shape, dtype=np.float32)
        T = len(self.timestamps)
        J = len(self.joint_names)
        if self.rotations.shape != (T, J, 3, 3):
            raise PrimocapError(
                f"motion rotations must be ({T}, {J}, 3, 3), got {self.rotations.shape}", self.source or None
            )
        if self.trans.shape != (T, 3):
            raise PrimocapError(f"motion trans must be ({T}, 3), got {self.trans.shape}", self.source or None)
        if T > 1 and not np.all(np.diff(self.timestamps) > 0):
            raise PrimocapError("motion timestamps must be strictly increasing", self.source or None)

    @property
    def num_frames(self) -> int:
        return len(self.timestamps)

    @property
    def duration(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0]) if self.num_frames else 0.0

    def torch(self, device=None, dtype=torch.float32):
        """(rotations (T,J,3,3), trans (T,3), shape (S,)) as tensors."""
        f = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
        return f(self.rotations), f(self.trans), f(self.shape)

    def axis_angle(self) -> np.ndarray:
        """(T, 3J) AMASS-style axis-angle ``poses``."""
        aa = rotmat_to_axis_angle(torch.as_tensor(self.rotations, dtype=torch.float64))
        return aa.reshape(self.num_frames, -1).numpy().astype(np.float32)

    def slice_time(self, start: float, duration: float) -> Motion:
        """Frames with ``start <= t - t0 < start + duration`` (t0 = first timestamp), times kept."""
        t = self.timestamps - self.timestamps[0]
        keep = (t >= start - 1e-9) & (t < start + duration - 1e-9)
        if not keep.any():
            raise PrimocapError(
                f"no frames in [{start}, {start + duration}) s; the motion lasts {self.duration:.3f} s",
                self.source or None,
            )
        return self.subset(np.nonzero(keep)[0])

    def subset(self, idx) -> Motion:
        return replace(self, timestamps=self.timestamps[idx], rotations=self.rotations[idx], trans=self.trans[idx])

    def interpolate(self, timestamps: np.ndarray) -> Motion:
        """Resample at new timestamps (seconds, inside the motion's span; clamped at the ends):
        SLERP for rotations, linear for translation."""
        rot, trans = interpolate_pose(self.timestamps, self.rotations, self.trans, timestamps)
        return replace(self, timestamps=np.asarray(timestamps, np.float64), rotations=rot, trans=trans)

    def save(self, path: str | Path, force: bool = False) -> Path:
        return save_npz_atomic(
            path,
            force=force,
            timestamps=self.timestamps,
            rotations=self.rotations,
            trans=self.trans,
            shape=self.shape,
            body_model=np.array(self.body_id),
            joint_names=np.array(self.joint_names),
            source=np.array(self.source),
            licence=np.array(self.licence),
        )

    @staticmethod
    def from_npz(data, path: str = "<npz>") -> Motion:
        missing = [
            k for k in ("timestamps", "rotations", "trans", "shape", "body_model", "joint_names") if k not in data
        ]
        if missing:
            raise PrimocapError(f"not a primocap motion file: missing {', '.join(missing)}", path)
        arrays = {k: data[k] for k in ("timestamps", "rotations", "trans", "shape", "body_model", "joint_names")}
        for k, nd in (("timestamps", 1), ("rotations", 4), ("trans", 2), ("shape", 1)):
            a = arrays[k]
            if a.ndim != nd or not np.issubdtype(a.dtype, np.number):
                raise PrimocapError(f"{k} must be a {nd}-D numeric array, got {a.dtype} of shape {a.shape}", path)
        if arrays["joint_names"].ndim != 1 or arrays["body_model"].ndim != 0:
            raise PrimocapError("joint_names must be a 1-D string array and body_model a string", path)
        return Motion(
            timestamps=data["timestamps"],
            rotations=data["rotations"],
            trans=data["trans"],
            shape=data["shape"],
            body_id=str(data["body_model"]),
            joint_names=[str(n) for n in data["joint_names"]],
            source=str(data["source"]) if "source" in data else path,
            licence=str(data["licence"]) if "licence" in data else "unknown",
        )

    @staticmethod
    def load(path: str | Path) -> Motion:
        path = Path(path)
        with load_npz(path) as data:
            return Motion.from_npz(data, str(path))


class load_npz:
    """``np.load(path, allow_pickle=False)`` as a context manager with primocap errors."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __enter__(self):
        if not self.path.exists():
            raise PrimocapError("file not found", self.path)
        try:
            self.data = np.load(self.path, allow_pickle=False)
        except Exception as e:  # zipfile raises many types on corrupt archives
            raise PrimocapError(f"not a readable .npz file ({e})", self.path) from None
        if not hasattr(self.data, "files"):
            raise PrimocapError("expected an .npz archive, found a single array", self.path)
        return _SafeNpz(self.data, self.path)

    def __exit__(self, *exc):
        self.data.close()
        return False


class _SafeNpz:
    """Mapping view of an NpzFile whose item access turns corruption into PrimocapError."""

    def __init__(self, data, path):
        self._data, self._path = data, path

    def __contains__(self, key):
        return key in self._data.files

    @property
    def files(self):
        return self._data.files

    def __getitem__(self, key):
        try:
            return self._data[key]
        except KeyError:
            raise PrimocapError(f"missing array {key!r}", self._path) from None
        except Exception as e:  # zipfile raises many types on corrupt members
            raise PrimocapError(f"array {key!r} is corrupt ({e})", self._path) from None


def nearest_times(t_src, t_query) -> np.ndarray:
    """Index into ``t_src`` (T,) increasing, T >= 1, of the time nearest each of ``t_query``
    (T',); a tie goes to the earlier. -> (T',) int64."""
    t_src, t_query = np.asarray(t_src, np.float64), np.asarray(t_query, np.float64)
    if len(t_src) == 1:
        return np.zeros(len(t_query), np.int64)
    j = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
    return np.where(np.abs(t_src[j - 1] - t_query) <= np.abs(t_src[j] - t_query), j - 1, j).astype(np.int64)


def interpolate_pose(t_src, rotations, trans, t_new):
    """SLERP rotations and lerp translations from ``t_src`` (T,) to ``t_new`` (T',).

    Args:
        t_src: (T,) increasing seconds; rotations (T, J, 3, 3); trans (T, 3).
        t_new: (T',) seconds; values outside [t_src[0], t_src[-1]] are clamped.
    Returns:
        rotations (T', J, 3, 3) float32 and trans (T', 3) float32.
    """
    t_src = np.asarray(t_src, np.float64)
    t_new = np.clip(np.asarray(t_new, np.float64), t_src[0], t_src[-1])
    if len(t_src) == 1:
        return (
            np.repeat(rotations[:1], len(t_new), 0).astype(np.float32),
            np.repeat(trans[:1], len(t_new), 0).astype(np.float32),
        )
    i1 = np.clip(np.searchsorted(t_src, t_new, side="right"), 1, len(t_src) - 1)
    i0 = i1 - 1
    w = (t_new - t_src[i0]) / (t_src[i1] - t_src[i0])
    R = torch.as_tensor(np.asarray(rotations), dtype=torch.float64)
    wt = torch.as_tensor(w)[:, None].expand(-1, R.shape[1])
    R0, R1 = R[i0], R[i1]
    rel = rotmat_to_axis_angle(R0.transpose(-1, -2) @ R1)
    Rn = R0 @ axis_angle_to_rotmat(rel * wt[..., None])
    tr = np.asarray(trans, np.float64)
    tn = tr[i0] * (1 - w)[:, None] + tr[i1] * w[:, None]
    return Rn.numpy().astype(np.float32), tn.astype(np.float32)

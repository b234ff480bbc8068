"""Input format for untracked point-cloud sequences.

A sequence is T frames, each an unordered set of N_i 3D points (N_i may differ from frame
to frame; no correspondence between frames is assumed), with one timestamp per frame.
primocap reads it in one of two layouts.

**A folder of per-frame files**

- One file per frame: ``.ply`` (ASCII or binary, little or big endian), ``.xyz`` (text,
  3 or more whitespace- or comma-separated columns, the first 3 are x y z), ``.npy``
  (a numeric array of shape (N, 3)) or ``.obj`` (the ``v x y z`` lines). Only vertex
  positions are used: faces, normals and colours are ignored. Hidden files (names starting
  with ``.``) and files with other suffixes are ignored.
- Frames are ordered by the natural order of their file names: ``frame_2.ply`` comes
  before ``frame_10.ply``.
- Timestamps, in seconds, come from the first of:

  1. ``timestamps.txt`` in the folder: one number per line, one line per frame file, in
     the sorted frame order (blank lines and lines starting with ``#`` are skipped);
  2. ``frames.csv`` in the folder: a header line ``file,timestamp`` and then one row
     ``<file name>,<seconds>`` for every frame file (rows may be in any order);
  3. ``--input-fps F`` when the folder has no index file: frame i (0-based, sorted order)
     is at ``i / F`` seconds.

  With none of them the folder is refused. A folder with both index files, or an index
  file together with ``--input-fps``, is refused as ambiguous.

**A single ``.npz`` file** (``numpy.savez``; no pickled objects) with the arrays

- ``points``: float, shape (sum N_i, 3), all frames' points concatenated in frame order;
- ``lengths``: integer, shape (T,), the number of points of each frame (sum = len(points));
- ``timestamps``: float, shape (T,), seconds.

**A folder of depth images** (one camera, or one subfolder per camera): read by
:mod:`primocap.io.depth` (``camera.json`` beside the frames), back-projected to world points;
at most :data:`DEPTH_MAX_POINTS` per frame are kept.

**Units and checks.** Coordinates are metres unless ``--units cm`` or ``--units mm`` is
given (they are then scaled to metres). A sequence is refused, with a message naming the
file and frame, when: a frame has no points or fewer than ``--min-points``; a coordinate is
NaN or infinite; timestamps are negative, repeated or not increasing; there is a single
frame (at least 2 are needed); or the points look like the wrong unit: if the largest
per-frame bounding-box diagonal exceeds 20 m (millimetres or centimetres suspected) or
is below 5 cm.

**Streaming.** ``read_sequence(..., stream=True)`` (what ``primocap capture`` uses) keeps no
points in memory: ``seq.points`` is then a :class:`LazyFrames`, and ``seq.points[i]`` reads
frame i from its file (a frame file, or rows of the ``.npz``'s ``points`` array: read in
place when the member is stored, from an anonymous temporary copy when it is compressed).
The checks above still run on the whole input before anything else, one frame at a time.

``primocap`` writes sequences in either layout: ``.npz`` as above, or a folder of binary
PLY files ``frame_00000.ply, frame_00001.ply, ...`` with ``timestamps.txt``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import operator
import re
import shutil
import struct
import tempfile
import weakref
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path, check_output_path, save_npz_atomic
from primocap.io.ply import POINT_FILE_SUFFIXES, ply_bytes, read_vertices

#: points kept per depth frame (a random subset; full-resolution frames hold far more than capture uses)
DEPTH_MAX_POINTS = 20000

__all__ = [
    "PointCloudSequence",
    "LazyFrames",
    "UNIT_SCALES",
    "read_sequence",
    "write_sequence",
    "sequence_from_arrays",
    "natural_sort_key",
    "MAX_EXTENT_M",
    "MIN_EXTENT_M",
]

#: Factor that turns a coordinate in the given unit into metres.
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: Largest per-frame bounding-box diagonal accepted, in metres.
MAX_EXTENT_M = 20.0
#: Smallest per-frame bounding-box diagonal accepted (frames with 2+ points), in metres.
MIN_EXTENT_M = 0.05

TIMESTAMPS_FILE = "timestamps.txt"
FRAMES_CSV = "frames.csv"
NPZ_KEYS = ("points", "lengths", "timestamps")


def natural_sort_key(name: str) -> tuple:
    """Sort key putting ``frame_2`` before ``frame_10`` (digit runs compare as numbers)."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), name


class LazyFrames(Sequence):
    """T frames read on demand: ``frames[i]`` calls ``load(i)`` -> (N_i, 3) float32 metres and
    keeps nothing, so a sequence far larger than memory can be visited window by window.

    ``lengths`` (optional, (T,) int64) gives the point counts without reading the frames."""

    def __init__(self, count: int, load: Callable[[int], np.ndarray], lengths: np.ndarray | None = None):
        self._count, self._load = int(count), load
        self.known_lengths = None if lengths is None else np.asarray(lengths, np.int64)

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(self._count))]
        i = operator.index(i)
        if i < 0:
            i += self._count
        if not 0 <= i < self._count:
            raise IndexError(f"frame {i} out of range for {self._count} frames")
        return self._load(i)

    def select(self, indices: np.ndarray) -> LazyFrames:
        """The frames at ``indices`` (int array), still lazy."""
        idx = np.asarray(indices, np.int64)
        lengths = None if self.known_lengths is None else self.known_lengths[idx]
        return LazyFrames(len(idx), lambda k: self._load(int(idx[k])), lengths)

    def scaled(self, factor: float) -> LazyFrames:
        """The frames multiplied by ``factor`` on reading (unit conversion)."""
        return LazyFrames(
            self._count, lambda k: (self._load(k).astype(np.float64) * factor).astype(np.float32), self.known_lengths
        )


@dataclasses.dataclass
class PointCloudSequence:
    """T frames of unordered points (metres) with timestamps (seconds).

    ``points[i]`` is an (N_i, 3) float32 array (``points`` is a list, or a :class:`LazyFrames`
    that reads each frame from disk when indexed); ``timestamps`` is (T,) float64;
    ``source`` says where the sequence came from (a path, or ``<memory>``);
    ``frame_names`` (optional) names each frame in error messages, e.g. its file name.
    """

    points: list[np.ndarray]
    timestamps: np.ndarray
    source: str = "<memory>"
    frame_names: list[str] | None = None

    @property
    def num_frames(self) -> int:
        return len(self.points)

    @property
    def lengths(self) -> np.ndarray:
        if isinstance(self.points, LazyFrames) and self.points.known_lengths is not None:
            return self.points.known_lengths.copy()
        return np.array([len(p) for p in self.points], dtype=np.int64)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame (0 for fewer than 2 frames)."""
        if len(self.timestamps) < 2:
            return 0.0
        return float(self.timestamps[-1] - self.timestamps[0])

    def frame_label(self, i: int) -> str:
        if self.frame_names is not None and i < len(self.frame_names):
            return f"frame {i} ({self.frame_names[i]})"
        return f"frame {i}"

    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        """All points concatenated, (sum N_i, 3) float32, and the (T,) int64 lengths."""
        if not self.points:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
        return np.concatenate(self.points, axis=0).astype(np.float32, copy=False), self.lengths

    def padded(self, device=None):
        """Zero-padded torch tensors: points (T, N_max, 3) float32 and lengths (T,) long."""
        import torch

        lengths = self.lengths
        nmax = int(lengths.max()) if len(lengths) else 0
        out = np.zeros((self.num_frames, nmax, 3), np.float32)
        for i, p in enumerate(self.points):
            out[i, : len(p)] = p
        return (torch.from_numpy(out).to(device), torch.from_numpy(lengths).long().to(device))

    def subset(self, indices) -> PointCloudSequence:
        """The frames picked by ``indices`` (a slice, integer indices or a boolean mask)."""
        idx = np.arange(self.num_frames)[indices]
        idx = np.atleast_1d(idx)
        names = None if self.frame_names is None else [self.frame_names[i] for i in idx]
        return PointCloudSequence(
            points=self.points.select(idx) if isinstance(self.points, LazyFrames) else [self.points[i] for i in idx],
            timestamps=np.asarray(self.timestamps, np.float64)[idx].copy(),
            source=self.source,
            frame_names=names,
        )

    def mapped(self, fn: Callable[[np.ndarray, int], np.ndarray]) -> PointCloudSequence:
        """The frames passed through ``fn(points (N, 3), frame index) -> (M, 3)``; lazily for a lazy sequence."""
        if isinstance(self.points, LazyFrames):
            src = self.points
            points = LazyFrames(len(src), lambda i: fn(src[i], i))
        else:
            points = [fn(p, i) for i, p in enumerate(self.points)]
        return dataclasses.replace(self, points=points)

    def extent(self) -> float:
        """Largest per-frame bounding-box diagonal, in metres (0 for no points)."""
        return max((_diagonal(p) for p in self.points), default=0.0)

    def validate(
        self, min_points: int = 1, allow_single_frame: bool = False, check_units: bool = True, units: str = "m"
    ) -> PointCloudSequence:
        """Raise :class:`PrimocapError` on a sequence primocap cannot use; return self."""
        src = self.source
        lazy = isinstance(self.points, LazyFrames)
        _check_structure(self)  # the frames of a lazy sequence are checked below, as they are read
        t = self.timestamps
        if self.num_frames == 0:
            raise PrimocapError("the sequence has no frames", src)
        if self.num_frames == 1 and not allow_single_frame:
            raise PrimocapError("the sequence has a single frame; primocap needs at least 2 frames", src)
        ext = 0.0  # largest per-frame diagonal, found in the same pass (one read of a lazy input)
        for i, p in enumerate(self.points):
            if lazy:
                _check_frame(self, i, p)
            if len(p) == 0:
                raise PrimocapError(f"{self.frame_label(i)} has no points", src)
            if len(p) < min_points:
                raise PrimocapError(
                    f"{self.frame_label(i)} has {len(p)} point{'s' if len(p) != 1 else ''}, fewer than the minimum {min_points}",
                    src,
                    hint="lower --min-points",
                )
            if not np.isfinite(p).all():
                bad = int((~np.isfinite(p).all(axis=1)).sum())
                raise PrimocapError(f"{self.frame_label(i)} has {bad} points with NaN or infinite coordinates", src)
            ext = max(ext, _diagonal(p))
        if not np.isfinite(t).all():
            i = int(np.flatnonzero(~np.isfinite(t))[0])
            raise PrimocapError(f"the timestamp of {self.frame_label(i)} is {t[i]}, not a finite number", src)
        if (t < 0).any():
            i = int(np.flatnonzero(t < 0)[0])
            raise PrimocapError(f"the timestamp of {self.frame_label(i)} is negative ({t[i]} s)", src)
        if len(t) > 1:
            dt = np.diff(t)
            if (dt <= 0).any():
                i = int(np.flatnonzero(dt <= 0)[0])
                a, b = self.frame_label(i), self.frame_label(i + 1)
                if dt[i] == 0:
                    msg = f"{a} and {b} have the same timestamp {t[i]} s"
                else:
                    msg = f"timestamps are not increasing: {b} is at {t[i + 1]} s, before {a} at {t[i]} s"
                raise PrimocapError(msg, src, hint="timestamps must be strictly increasing")
        if check_units:
            _check_units(self, units, ext)
        return self


def _diagonal(p: np.ndarray) -> float:
    """Bounding-box diagonal of one frame, metres (0 below 2 points)."""
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(p.max(axis=0).astype(np.float64) - p.min(axis=0)))


def _check_frame(seq: PointCloudSequence, i: int, p) -> None:
    if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 3:
        shape = getattr(p, "shape", type(p).__name__)
        raise PrimocapError(f"{seq.frame_label(i)}: points must have shape (N, 3), got {shape}", seq.source)


def _check_structure(seq: PointCloudSequence) -> None:
    src = seq.source
    if not isinstance(seq.points, LazyFrames):  # lazy frames are checked as they are read
        for i, p in enumerate(seq.points):
            _check_frame(seq, i, p)
    t = np.asarray(seq.timestamps)
    if t.ndim != 1 or len(t) != len(seq.points):
        raise PrimocapError(
            f"{len(seq.points)} frames but timestamps of shape {t.shape} (expected ({len(seq.points)},))", src
        )


def _check_units(seq: PointCloudSequence, units: str, ext: float) -> None:
    """``ext``: the largest per-frame bounding-box diagonal (:meth:`PointCloudSequence.extent`)."""
    if ext > MAX_EXTENT_M:
        if units == "m":
            guess = "mm" if ext > 300 else "cm"
            name = {"mm": "millimetres", "cm": "centimetres"}[guess]
            raise PrimocapError(
                f"the cloud spans {ext:.1f} m: are the points in {name}? pass --units {guess}", seq.source
            )
        raise PrimocapError(
            f"the cloud spans {ext:.1f} m even with --units {units}: check the units of the points", seq.source
        )
    if 0 < ext < MIN_EXTENT_M or (ext == 0 and (seq.lengths >= 2).any()):
        raise PrimocapError(
            f"the cloud spans only {ext:.4f} m, too small for a person: coordinates are expected in "
            f"metres (read with --units {units}); are they in another unit?",
            seq.source,
        )


def sequence_from_arrays(
    points_list: Sequence, timestamps, source: str = "<memory>", frame_names: list[str] | None = None
) -> PointCloudSequence:
    """Build a sequence from (N_i, 3) arrays (metres) and T timestamps (seconds).

    Shapes are checked; call :meth:`PointCloudSequence.validate` for the content checks.
    """
    pts = []
    for i, p in enumerate(points_list):
        a = np.asarray(p)
        if a.dtype.kind not in "iuf" or a.ndim != 2 or a.shape[1] != 3:
            if a.size == 0 and a.dtype.kind in "iuf":
                a = a.reshape(0, 3)
            else:
                raise PrimocapError(
                    f"frame {i}: points must be a numeric (N, 3) array, got shape {a.shape} dtype {a.dtype}", source
                )
        pts.append(np.ascontiguousarray(a, dtype=np.float32))
    t = np.asarray(timestamps)
    if t.dtype.kind not in "iuf":
        raise PrimocapError(f"timestamps must be numbers, got dtype {t.dtype}", source)
    seq = PointCloudSequence(pts, t.astype(np.float64), source, frame_names)
    _check_structure(seq)
    return seq


# ----------------------------------------------------------------------------- reading


def _units_scale(units: str) -> float:
    try:
        return UNIT_SCALES[units]
    except (KeyError, TypeError):
        raise PrimocapError(f"unknown units {units!r}; use one of {', '.join(UNIT_SCALES)}") from None


def read_sequence(
    path: str | Path,
    input_fps: float | None = None,
    units: str = "m",
    min_points: int = 1,
    allow_single_frame: bool = False,
    check_units: bool = True,
    stream: bool = False,
) -> PointCloudSequence:
    """Read and validate a point-cloud sequence (a folder of frame files or one ``.npz``).

    ``stream=True`` keeps no points in memory (``points`` is a :class:`LazyFrames`); the input
    is still validated, frame by frame, before this returns."""
    path = Path(path)
    scale = _units_scale(units)
    if input_fps is not None:
        try:
            ok = math.isfinite(float(input_fps)) and float(input_fps) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise PrimocapError(f"--input-fps must be a positive number, got {input_fps!r}")
    if not path.exists():
        raise PrimocapError("input does not exist", path, hint="expected a folder of frame files or a .npz sequence")
    if path.is_dir():
        from primocap.io.depth import is_depth_folder, read_depth_sequence

        if is_depth_folder(path):
            if scale != 1.0:
                raise PrimocapError(
                    "depth frames carry their own scale (depth_scale in camera.json); do not pass --units", path
                )
            seq = read_depth_sequence(path, input_fps, stream=stream, max_points=DEPTH_MAX_POINTS)
        else:
            seq = _read_folder(path, input_fps, stream)
    elif path.suffix.lower() in POINT_FILE_SUFFIXES:
        raise PrimocapError("this is a single frame file; pass the folder that holds all the frame files", path)
    else:
        if input_fps is not None:
            raise PrimocapError("a .npz sequence has its own timestamps; do not pass --input-fps", path)
        seq = _read_npz_lazy(path) if stream else _read_npz(path)
    if scale != 1.0:
        if isinstance(seq.points, LazyFrames):
            seq.points = seq.points.scaled(scale)
        else:
            seq.points = [(p.astype(np.float64) * scale).astype(np.float32) for p in seq.points]
    return seq.validate(
        min_points=min_points, allow_single_frame=allow_single_frame, check_units=check_units, units=units
    )


def _frame_files(folder: Path) -> list[Path]:
    files = [
        p
        for p in folder.iterdir()
        if p.suffix.lower() in POINT_FILE_SUFFIXES and not p.name.startswith(".") and p.is_file()
    ]
    if not files:
        raise PrimocapError(
            f"no frame files found in the folder (supported: {', '.join(POINT_FILE_SUFFIXES)} files, "
            "or pass a .npz sequence)",
            folder,
        )
    return sorted(files, key=lambda p: natural_sort_key(p.name))


def _read_folder(folder: Path, input_fps: float | None, stream: bool = False) -> PointCloudSequence:
    files = _frame_files(folder)
    names = [p.name for p in files]
    t = folder_timestamps(folder, names, input_fps)
    if stream:
        points = LazyFrames(len(files), lambda i: read_vertices(files[i]).astype(np.float32))
    else:
        points = [read_vertices(p).astype(np.float32) for p in files]
    return PointCloudSequence(points, t, str(folder), names)


def folder_timestamps(folder: Path, names: list[str], input_fps: float | None) -> np.ndarray:
    """(T,) seconds of a folder's frame files ``names`` (sorted order): from ``timestamps.txt``,
    ``frames.csv`` or ``input_fps`` (see the module doc); also used for depth camera folders."""
    ts_file, csv_file = folder / TIMESTAMPS_FILE, folder / FRAMES_CSV
    has_ts, has_csv = ts_file.is_file(), csv_file.is_file()
    if has_ts and has_csv:
        raise PrimocapError(f"both {TIMESTAMPS_FILE} and {FRAMES_CSV} are present; keep only one", folder)
    if (has_ts or has_csv) and input_fps is not None:
        index = ts_file if has_ts else csv_file
        raise PrimocapError(f"--input-fps was given but the folder has {index.name}; use one or the other", folder)
    if has_ts:
        t = _read_timestamps_txt(ts_file, len(names))
    elif has_csv:
        t = _read_frames_csv(csv_file, names)
    elif input_fps is not None:
        t = np.arange(len(names), dtype=np.float64) / float(input_fps)
    else:
        raise PrimocapError(
            "the folder has no timestamps; give them in one of 3 ways: a timestamps.txt file (one time in "
            "seconds per line, one line per frame file in sorted order), a frames.csv file (header "
            "'file,timestamp', one row per frame file), or --input-fps for evenly spaced frames",
            folder,
        )
    return t


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8-sig", errors="replace")
    except OSError as e:
        raise PrimocapError(f"cannot read file: {e.strerror or e}", path) from None


def _parse_float(s: str, path: Path, where: str) -> float:
    try:
        return float(s)
    except ValueError:
        raise PrimocapError(f"{where}: {s.strip()[:40]!r} is not a number (seconds)", path) from None


def _read_timestamps_txt(path: Path, n_files: int) -> np.ndarray:
    vals = []
    for lineno, ln in enumerate(_read_text(path).splitlines(), start=1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        vals.append(_parse_float(s, path, f"line {lineno}"))
    if len(vals) != n_files:
        raise PrimocapError(
            f"has {len(vals)} timestamps but the folder has {n_files} frame files (one line per frame file)",
            path,
        )
    return np.asarray(vals, np.float64)


def _read_frames_csv(path: Path, names: list[str]) -> np.ndarray:
    rows = list(csv.reader(io.StringIO(_read_text(path))))
    rows = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)]
    if not rows or [c.strip().lower() for c in rows[0][1]] != ["file", "timestamp"]:
        raise PrimocapError("the first line must be the header 'file,timestamp'", path)
    mapping: dict[str, float] = {}
    for lineno, r in rows[1:]:
        if len(r) != 2:
            raise PrimocapError(f"line {lineno}: expected 2 columns 'file,timestamp', found {len(r)}", path)
        name = r[0].strip()
        if name in mapping:
            raise PrimocapError(f"line {lineno}: {name!r} is listed twice", path)
        mapping[name] = _parse_float(r[1], path, f"line {lineno}")
    missing = [n for n in names if n not in mapping]
    extra = sorted(set(mapping) - set(names))
    if missing or extra:
        parts = [f"has {len(mapping)} rows but the folder has {len(names)} frame files"]
        if missing:
            parts.append(f"no row for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
        if extra:
            parts.append(f"rows for missing files {', '.join(extra[:5])}{' ...' if len(extra) > 5 else ''}")
        raise PrimocapError("; ".join(parts), path)
    return np.asarray([mapping[n] for n in names], np.float64)


def _open_npz_check(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise PrimocapError(f"cannot read file: {e.strerror or e}", path) from None
    if magic[:2] != b"PK":
        raise PrimocapError("not a .npz (zip) file; expected a folder of frame files or a .npz sequence", path)


def _missing_keys(path: Path, files: list[str]) -> None:
    missing = [k for k in NPZ_KEYS if k not in files]
    if missing:
        raise PrimocapError(
            f"the .npz has no {', '.join(repr(k) for k in missing)} array"
            f"{'s' if len(missing) > 1 else ''} (it needs points, lengths and timestamps; "
            f"found: {', '.join(files) or 'nothing'})",
            path,
        )


def _check_npz_arrays(path: Path, pts_shape: tuple, pts_dtype: np.dtype, lengths: np.ndarray, t: np.ndarray) -> None:
    """The structural checks of a .npz sequence (``points`` known by its shape and dtype only)."""
    if pts_dtype.kind not in "iuf" or len(pts_shape) != 2 or pts_shape[1] != 3:
        raise PrimocapError(
            f"'points' must be a float array of shape (N, 3), got shape {pts_shape} dtype {pts_dtype}", path
        )
    if lengths.dtype.kind not in "iu" or lengths.ndim != 1:
        raise PrimocapError(
            f"'lengths' must be a 1-D integer array, got shape {lengths.shape} dtype {lengths.dtype}", path
        )
    if t.dtype.kind not in "iuf" or t.ndim != 1:
        raise PrimocapError(
            f"'timestamps' must be a 1-D float array (seconds), got shape {t.shape} dtype {t.dtype}", path
        )
    if (lengths < 0).any():
        i = int(np.flatnonzero(lengths < 0)[0])
        raise PrimocapError(f"'lengths' has a negative value {lengths[i]} for frame {i}", path)
    total = int(lengths.astype(np.int64).sum()) if len(lengths) else 0
    if total != pts_shape[0]:
        raise PrimocapError(f"'lengths' sums to {total} but 'points' has {pts_shape[0]} rows", path)
    if len(t) != len(lengths):
        raise PrimocapError(f"'timestamps' has {len(t)} entries but 'lengths' has {len(lengths)} frames", path)


def _read_npz(path: Path) -> PointCloudSequence:
    _open_npz_check(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            _missing_keys(path, z.files)
            arrays = {k: z[k] for k in NPZ_KEYS}
    except PrimocapError:
        raise
    except Exception as e:  # noqa: BLE001 - any failure means a corrupt file
        raise PrimocapError(f"cannot read the .npz (corrupt or not numpy data): {e}", path) from None
    pts, lengths, t = arrays["points"], arrays["lengths"], arrays["timestamps"]
    _check_npz_arrays(path, pts.shape, pts.dtype, lengths, t)
    splits = np.cumsum(lengths.astype(np.int64))[:-1]
    frames = [np.ascontiguousarray(p, dtype=np.float32) for p in np.split(pts, splits)] if len(lengths) else []
    return PointCloudSequence(frames, t.astype(np.float64), str(path), None)


class _NpyRows:
    """Row reads of the 2-D array in one .npz member, without loading the array: in place when
    the member is stored, else from an anonymous temporary copy (deleted when this is collected)."""

    def __init__(self, path: Path, member: zipfile.ZipInfo, zf: zipfile.ZipFile):
        self.path = path
        if member.compress_type == zipfile.ZIP_STORED:
            f = open(path, "rb")
            f.seek(member.header_offset)
            head = f.read(30)
            if len(head) < 30 or head[:4] != b"PK\x03\x04":
                f.close()
                raise PrimocapError("corrupt .npz: bad local header of 'points'", path)
            n_name, n_extra = struct.unpack("<HH", head[26:30])
            f.seek(member.header_offset + 30 + n_name + n_extra)
        else:
            f = tempfile.TemporaryFile()
            try:
                with zf.open(member) as src:  # checks the CRC at the end
                    shutil.copyfileobj(src, f, 1 << 24)
            except Exception:
                f.close()
                raise
            f.seek(0)
        size = member.file_size
        self._finalizer = weakref.finalize(self, f.close)
        self.file, start = f, f.tell()
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        self.shape, self.fortran, self.dtype, self.data = tuple(shape), fortran, dtype, f.tell()
        self.row_bytes = dtype.itemsize * (int(np.prod(shape[1:])) if len(shape) > 1 else 1)
        if dtype.hasobject:
            raise PrimocapError(
                "cannot read the .npz: 'points' holds Python objects (only numeric arrays are loaded)", path
            )
        need = self.data - start + self.row_bytes * (shape[0] if shape else 0)
        if need > size:
            raise PrimocapError(f"corrupt .npz: 'points' needs {need} bytes but the member has {size}", path)

    def rows(self, a: int, b: int) -> np.ndarray:
        """Rows [a, b) as a new float32 array."""
        self.file.seek(self.data + a * self.row_bytes)
        buf = self.file.read((b - a) * self.row_bytes)
        if len(buf) != (b - a) * self.row_bytes:
            raise PrimocapError(f"the .npz is truncated: rows {a}..{b} of 'points' cannot be read", self.path)
        return np.frombuffer(buf, dtype=self.dtype).reshape(b - a, *self.shape[1:]).astype(np.float32)


def _read_npz_lazy(path: Path) -> PointCloudSequence:
    """Like :func:`_read_npz`, but the points stay on disk (``points`` is a :class:`LazyFrames`)."""
    _open_npz_check(path)
    try:
        with zipfile.ZipFile(path) as zf:
            names = {n[:-4] if n.endswith(".npy") else n: n for n in zf.namelist()}
            _missing_keys(path, list(names))
            small = {}
            for k in ("lengths", "timestamps"):
                with zf.open(names[k]) as f:
                    small[k] = np.lib.format.read_array(f, allow_pickle=False)
            rows = _NpyRows(path, zf.getinfo(names["points"]), zf)
    except PrimocapError:
        raise
    except Exception as e:  # noqa: BLE001 - any failure means a corrupt file
        raise PrimocapError(f"cannot read the .npz (corrupt or not numpy data): {e}", path) from None
    lengths, t = small["lengths"], small["timestamps"]
    _check_npz_arrays(path, rows.shape, rows.dtype, lengths, t)
    if rows.fortran:  # column-major rows cannot be read one frame at a time
        return _read_npz(path)
    ends = np.cumsum(lengths.astype(np.int64))
    starts = ends - lengths.astype(np.int64)
    frames = LazyFrames(len(lengths), lambda i: rows.rows(int(starts[i]), int(ends[i])), lengths.astype(np.int64))
    return PointCloudSequence(frames, t.astype(np.float64), str(path), None)


# ----------------------------------------------------------------------------- writing


def write_sequence(path: str | Path, seq: PointCloudSequence, format: str = "npz", force: bool = False) -> Path:
    """Write ``seq`` as one ``.npz`` (``format="npz"``) or a folder of PLY frames
    with ``timestamps.txt`` (``format="ply"``), atomically.

    An existing ``path`` is refused unless ``force``.
    """
    path = Path(path)
    _check_structure(seq)
    if format == "npz":
        check_output_path(path, force)
        pts, lengths = seq.packed()
        save_npz_atomic(
            path,
            force=force,
            points=pts.astype(np.float32),
            lengths=lengths.astype(np.int64),
            timestamps=np.asarray(seq.timestamps, np.float64),
        )
        return path
    if format != "ply":
        raise PrimocapError(f"unknown sequence format {format!r}; use 'npz' or 'ply'")
    check_output_path(path, force)
    if path.exists() and not path.is_dir():
        raise PrimocapError("output exists and is a file; cannot replace it with a folder", path)
    width = max(5, len(str(max(seq.num_frames - 1, 0))))
    with atomic_path(path, force=force) as tmp:
        tmp.mkdir()
        for i, p in enumerate(seq.points):
            (tmp / f"frame_{i:0{width}d}.ply").write_bytes(ply_bytes(p, None, binary=True))
        stamps = "".join(f"{float(x)!r}\n" for x in np.asarray(seq.timestamps, np.float64))
        (tmp / TIMESTAMPS_FILE).write_text(stamps)
    return path

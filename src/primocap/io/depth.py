"""Depth images as input: per-camera folders of depth frames, back-projected to point clouds.

**A depth camera folder** holds

- ``camera.json``: ``fx``, ``fy``, ``cx``, ``cy`` (pixels), ``width``, ``height`` (pixels);
  optional ``depth_scale`` (raw value per metre for PNG frames, default 1000: millimetres) and
  ``camera_to_world`` (a 4x4 row-major matrix taking camera coordinates to world coordinates,
  in the OpenCV camera convention: x right, y down, z forward; default identity: the camera at
  the origin looking along +z);
- one depth frame per time: a 16-bit ``.png`` (raw values, divided by ``depth_scale``) or a
  float ``.npy`` of shape (height, width) in metres; 0 (or NaN) means no measurement;
- timestamps exactly as for point-cloud folders (``timestamps.txt``, ``frames.csv`` or
  ``--input-fps``; see :mod:`primocap.io.pointclouds`).

Pixel (u, v) (column, row, 0-based) with depth d is the point ``(d (u - cx) / fx, d (v - cy) / fy,
d)`` in camera coordinates, then ``camera_to_world`` applies.

**Several cameras**: a folder whose subfolders are depth camera folders (each with its own
``camera.json``, frames and timestamps). Frames with the same timestamp (to 0.1 ms) are merged
into one cloud; a timestamp seen by some cameras only gives a cloud of those cameras.

**World Z up.** primocap's world has Z up. A camera 1.2 m high at (0, -3, 1.2) looking
horizontally along +y (towards the origin) has ``camera_to_world`` rows ``[1, 0, 0, 0]``,
``[0, 0, 1, -3]``, ``[0, -1, 0, 1.2]``, ``[0, 0, 0, 1]``: its x (right) is world +x, its y
(down) is world -z, its z (forward) is world +y (:func:`look_at` builds such matrices).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path, check_output_path

CAMERA_FILE = "camera.json"
DEPTH_SUFFIXES = (".png", ".npy")


@dataclass(frozen=True)
class DepthCamera:
    """A pinhole depth camera (intrinsics in pixels, ``camera_to_world`` 4x4, OpenCV axes)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    depth_scale: float = 1000.0
    camera_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))

    @classmethod
    def load(cls, path: Path) -> DepthCamera:
        """Read and check ``camera.json``; errors name the file and the field."""
        try:
            d = json.loads(Path(path).read_text())
        except OSError as e:
            raise PrimocapError(f"cannot read camera file: {e.strerror or e}", path) from None
        except ValueError as e:
            raise PrimocapError(f"camera file is not valid JSON ({e})", path) from None
        if not isinstance(d, dict):
            raise PrimocapError("camera file must hold a JSON object", path)
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
        if missing:
            raise PrimocapError(
                f"camera file lacks {', '.join(missing)}", path, hint="fx, fy, cx, cy, width, height in pixels"
            )
        vals = {}
        for k in ("fx", "fy", "cx", "cy", "depth_scale"):
            if k in d:
                v = d[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise PrimocapError(f"camera file: {k} must be a number, got {v!r}", path)
                vals[k] = float(v)
        for k in ("fx", "fy", "depth_scale"):
            if k in vals and vals[k] <= 0:
                raise PrimocapError(f"camera file: {k} must be positive, got {vals[k]}", path)
        for k in ("width", "height"):
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise PrimocapError(f"camera file: {k} must be a positive whole number of pixels, got {v!r}", path)
            vals[k] = v
        M = np.eye(4)
        if "camera_to_world" in d:
            try:
                M = np.asarray(d["camera_to_world"], dtype=np.float64)
            except (TypeError, ValueError):
                M = np.zeros(0)
            if M.shape != (4, 4) or not np.isfinite(M).all():
                raise PrimocapError("camera file: camera_to_world must be a 4x4 matrix of numbers (row-major)", path)
            R = M[:3, :3]
            if (
                not np.allclose(R @ R.T, np.eye(3), atol=1e-4)
                or np.linalg.det(R) < 0
                or not np.allclose(M[3], [0, 0, 0, 1])
            ):
                raise PrimocapError(
                    "camera file: camera_to_world must be a rigid transform (rotation, translation, last row 0 0 0 1)",
                    path,
                )
        return cls(camera_to_world=M, **vals)

    def to_json(self) -> str:
        d = {k: getattr(self, k) for k in ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")}
        d["camera_to_world"] = np.asarray(self.camera_to_world).tolist()
        return json.dumps(d, indent=1)

    def backproject(self, depth_m: np.ndarray) -> np.ndarray:
        """(height, width) depth in metres (0 or NaN: none) -> (N, 3) float32 world points."""
        v, u = np.nonzero(np.isfinite(depth_m) & (depth_m > 0))
        d = depth_m[v, u].astype(np.float64)
        cam = np.stack([d * (u - self.cx) / self.fx, d * (v - self.cy) / self.fy, d], -1)
        M = np.asarray(self.camera_to_world, np.float64)
        return (cam @ M[:3, :3].T + M[:3, 3]).astype(np.float32)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) world points -> pixel column u, row v (floats) and depth z (metres) per point."""
        M = np.linalg.inv(np.asarray(self.camera_to_world, np.float64))
        q = points @ M[:3, :3].T + M[:3, 3]
        z = q[:, 2]
        zs = np.where(z > 1e-9, z, np.nan)
        return self.fx * q[:, 0] / zs + self.cx, self.fy * q[:, 1] / zs + self.cy, z


def look_at(position, target, width: int = 320, height: int = 240, fov_deg: float = 60.0) -> DepthCamera:
    """A camera at ``position`` looking at ``target`` (world Z up), horizontal field of view ``fov_deg``."""
    p, t = np.asarray(position, np.float64), np.asarray(target, np.float64)
    fwd = t - p
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        raise PrimocapError("look_at: a camera looking straight up or down needs another convention")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    M = np.eye(4)
    M[:3, :3] = np.stack([right, down, fwd], -1)
    M[:3, 3] = p
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return DepthCamera(f, f, (width - 1) / 2, (height - 1) / 2, width, height, 1000.0, M)


def render_depth(camera: DepthCamera, surface: np.ndarray, radius_px: int = 1) -> np.ndarray:
    """A z-buffer (height, width) in metres (0: empty) of dense surface samples (N, 3): each
    sample writes its depth to the pixels within ``radius_px``, the nearest wins."""
    u, v, z = camera.project(surface)
    ok = np.isfinite(u) & (z > 0)
    u, v, z = np.rint(u[ok]).astype(np.int64), np.rint(v[ok]).astype(np.int64), z[ok]
    depth = np.full(camera.height * camera.width, np.inf)
    for du in range(-radius_px, radius_px + 1):
        for dv in range(-radius_px, radius_px + 1):
            uu, vv = u + du, v + dv
            inside = (uu >= 0) & (uu < camera.width) & (vv >= 0) & (vv < camera.height)
            np.minimum.at(depth, vv[inside] * camera.width + uu[inside], z[inside])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(camera.height, camera.width)


def is_depth_folder(folder: Path) -> bool:
    """A depth camera folder, or a folder of them."""
    folder = Path(folder)
    return (folder / CAMERA_FILE).is_file() or any((p / CAMERA_FILE).is_file() for p in folder.iterdir() if p.is_dir())


def _depth_files(folder: Path) -> list[Path]:
    from primocap.io.pointclouds import natural_sort_key

    files = [
        p for p in folder.iterdir() if p.suffix.lower() in DEPTH_SUFFIXES and p.is_file() and not p.name.startswith(".")
    ]
    if not files:
        raise PrimocapError(f"no depth frames ({', '.join(DEPTH_SUFFIXES)}) in the camera folder", folder)
    return sorted(files, key=lambda p: natural_sort_key(p.name))


def read_depth_frame(path: Path, camera: DepthCamera) -> np.ndarray:
    """One depth frame in metres, (height, width) float64; checks its size against the camera."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            d = np.load(path, allow_pickle=False).astype(np.float64)
        else:
            from PIL import Image

            with Image.open(path) as im:
                raw = np.asarray(im)
            if raw.ndim != 2 or raw.dtype.kind not in "ui":
                raise PrimocapError(f"a depth PNG must be one 16-bit channel, got mode {im.mode}", path)
            d = raw.astype(np.float64) / camera.depth_scale
    except PrimocapError:
        raise
    except (OSError, ValueError) as e:
        raise PrimocapError(f"cannot read depth frame ({e})", path) from None
    if d.shape != (camera.height, camera.width):
        raise PrimocapError(
            f"depth frame is {d.shape[1]}x{d.shape[0]} pixels, camera.json says {camera.width}x{camera.height}", path
        )
    return d


def _camera_folders(folder: Path) -> list[Path]:
    if (folder / CAMERA_FILE).is_file():
        return [folder]
    from primocap.io.pointclouds import natural_sort_key

    subs = sorted(
        (p for p in folder.iterdir() if p.is_dir() and (p / CAMERA_FILE).is_file()),
        key=lambda p: natural_sort_key(p.name),
    )
    if not subs:
        raise PrimocapError(f"no {CAMERA_FILE} in the folder or its subfolders", folder)
    return subs


def read_depth_sequence(
    folder: str | Path, input_fps: float | None = None, stream: bool = False, max_points: int | None = None
):
    """A :class:`primocap.io.pointclouds.PointCloudSequence` from one or several depth camera
    folders (see the module doc). ``max_points``: keep at most this many points per frame (a
    reproducible random subset), as full-resolution depth frames hold far more than capture uses."""
    from primocap.io.pointclouds import LazyFrames, PointCloudSequence, folder_timestamps

    folder = Path(folder)
    cams, frames, times = [], [], []
    for f in _camera_folders(folder):
        cam = DepthCamera.load(f / CAMERA_FILE)
        files = _depth_files(f)
        cams.append(cam)
        frames.append(files)
        times.append(folder_timestamps(f, [p.name for p in files], input_fps))
    by_key: dict[int, list[tuple[int, int]]] = {}  # timestamp (0.1 ms) -> (camera, frame) pairs
    for c, ts in enumerate(times):
        for i, k in enumerate(np.rint(np.asarray(ts) * 1e4).astype(np.int64)):
            by_key.setdefault(int(k), []).append((c, i))
    keys = sorted(by_key)
    members = [by_key[k] for k in keys]
    names = ["+".join(f"{frames[c][i].parent.name}/{frames[c][i].name}" for c, i in m) for m in members]

    def load(k: int) -> np.ndarray:
        pts = [cams[c].backproject(read_depth_frame(frames[c][i], cams[c])) for c, i in members[k]]
        p = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
        if max_points is not None and len(p) > max_points:
            p = p[np.sort(np.random.default_rng(k).choice(len(p), max_points, replace=False))]
        return p

    t = np.asarray(keys, np.float64) / 1e4
    points = LazyFrames(len(keys), load) if stream else [load(k) for k in range(len(keys))]
    return PointCloudSequence(points, t, str(folder), names)


def write_depth_folder(
    folder: Path, camera: DepthCamera, depths: list[np.ndarray], timestamps, force: bool = False
) -> Path:
    """Write a depth camera folder: ``camera.json``, 16-bit PNG frames (``depth_scale`` raw units
    per metre) and ``timestamps.txt``; refuses an existing folder without ``force``."""
    from PIL import Image

    folder = Path(folder)
    check_output_path(folder, force)
    with atomic_path(folder, force=force) as tmp:
        tmp.mkdir(parents=True)
        (tmp / CAMERA_FILE).write_text(camera.to_json())
        for i, d in enumerate(depths):
            raw = np.rint(np.asarray(d) * camera.depth_scale)
            if raw.max(initial=0) > 65535:
                raise PrimocapError(
                    f"depth beyond {65535 / camera.depth_scale:.1f} m does not fit a 16-bit PNG at depth_scale {camera.depth_scale}",
                    folder,
                )
            Image.fromarray(raw.astype(np.uint16)).save(tmp / f"depth_{i:05d}.png")
        (tmp / "timestamps.txt").write_text("".join(f"{float(t):.6f}\n" for t in timestamps))
    return folder


__all__ = ["DepthCamera", "look_at", "render_depth", "read_depth_sequence", "write_depth_folder", "is_depth_folder"]

"""Synthesize untracked point-cloud sequences from a motion, with their ground truth.

The motion is decoded on the full-resolution body, ``N`` points per frame are sampled
uniformly by area at ``fps`` frames per second; optional Gaussian noise, outliers and
multi-view visibility (only points seen by ``K`` virtual cameras around the subject, which
removes self-occluded surface). The ground truth (the motion and its full-resolution mesh
vertices at 30 fps over the same window) is written beside the clouds. Deterministic for a
given seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import minimum_filter

from primocap.body.base import BodyModel
from primocap.body.metrics import posed_surface
from primocap.data.motion import Motion
from primocap.errors import PrimocapError
from primocap.geometry.sampling import sample_surface
from primocap.io.atomic import atomic_path, check_output_path
from primocap.io.pointclouds import PointCloudSequence, sequence_from_arrays, write_sequence

GT_FPS = 30.0


@dataclass
class SynthSettings:
    """How to sample the input clouds (the options of ``primocap synth``)."""

    points: int = 1000
    """Points per frame (uniform by area on the full-resolution body)."""
    fps: float = 10.0
    """Input frame rate of the synthesized clouds."""
    start: float = 0.0
    """Window start, seconds from the motion's first frame."""
    duration: float | None = None
    """Window length in seconds (default: to the end of the motion)."""
    noise_mm: float = 0.0
    """Gaussian noise (standard deviation, mm) added to every point."""
    outliers: float = 0.0
    """Fraction of points replaced by uniform outliers around the body."""
    views: int = 0
    """Keep only the points visible from this many virtual cameras around the subject (0: all)."""
    shape: str | None = None
    """Body shape instead of the one estimated from the motion: Anny phenotypes in [0, 1] as
    ``gender=0.2,weight=0.9,height=0.3`` (unnamed ones keep their value), or ``random``: a draw
    across the phenotype range (adults), reproducible from --seed. The root trajectory is scaled
    by the change in leg length and the body put back on the ground."""
    floor: bool = False
    """Add points of the ground plane (z = 0) in a 4 m square around the subject, as a depth
    camera sees the floor (half as many as --points per frame)."""
    clutter: int = 0
    """Add this many boxes (0.3-1 m) 2-3.5 m from the subject, points on their surfaces (a tenth
    of --points each per frame), as a room around the subject."""
    depth_cameras: int = 0
    """Also write depth images (16-bit PNG, camera.json) from this many cameras around the subject
    to OUT/depth/camera_K, the input format of ``primocap capture`` for depth (0: none)."""
    seed: int = 0


def window_timestamps(motion: Motion, fps: float, start: float, duration: float | None) -> np.ndarray:
    """Regular timestamps at ``fps`` inside [t0 + start, t0 + start + duration] (motion time)."""
    if not (fps > 0 and math.isfinite(fps)):
        raise PrimocapError(f"--fps must be positive, got {fps}")
    if start < 0:
        raise PrimocapError(f"--start must be >= 0, got {start}")
    t0 = motion.timestamps[0] + start
    end = motion.timestamps[-1] if duration is None else min(motion.timestamps[-1], t0 + duration)
    if duration is not None and duration <= 0:
        raise PrimocapError(f"--duration must be positive, got {duration}")
    if end <= t0:
        raise PrimocapError(
            f"the window starts at {start} s but the motion lasts {motion.duration:.3f} s", motion.source
        )
    n = int(math.floor((end - t0) * fps + 1e-6)) + 1
    return t0 + np.arange(n) / fps


def decode_vertices(body: BodyModel, motion: Motion, chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, V, 3) vertices and (T, J, 3) joints of ``motion`` on ``body`` (no grad, chunked)."""
    R, tr, sh = motion.torch()
    return posed_surface(body, sh, R, tr, chunk)


def camera_positions(views: int, center: np.ndarray, radius: float = 3.0, height: float = 1.2) -> np.ndarray:
    """(K, 3) cameras evenly spaced on a circle around ``center`` at ``height`` metres."""
    ang = 2 * np.pi * np.arange(views) / views + np.pi / 2
    return np.stack([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang), np.full(views, height)], -1)


def visible_mask(
    points: np.ndarray, surface: np.ndarray, cams: np.ndarray, res: int = 160, tol: float = 0.03
) -> np.ndarray:
    """(N,) bool: which points are seen by at least one camera (z-buffer of ``surface`` samples).

    Each camera looks at the points' centroid with a pinhole projection at ``res`` x ``res``;
    a point is visible when its depth is within ``tol`` metres of the nearest surface sample
    that projects to the same pixel.
    """
    seen = np.zeros(len(points), bool)
    center = surface.mean(0)
    for c in cams:
        fwd = center - c
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right) + 1e-12
        up = np.cross(right, fwd)
        M = np.stack([right, up, fwd])

        def project(x, c=c, M=M):
            q = (x - c) @ M.T
            z = np.maximum(q[:, 2], 1e-6)
            u = q[:, 0] / z
            v = q[:, 1] / z
            return u, v, z

        us, vs, zs = project(surface)
        scale = 0.5 * res / max(np.abs(us).max(), np.abs(vs).max(), 1e-6)
        iu = np.clip((us * scale + res / 2).astype(int), 0, res - 1)
        iv = np.clip((vs * scale + res / 2).astype(int), 0, res - 1)
        depth = np.full(res * res, np.inf)
        np.minimum.at(depth, iv * res + iu, zs)
        # close the holes between splatted samples so hidden points cannot leak through
        depth = minimum_filter(depth.reshape(res, res), size=3).ravel()
        up_, vp, zp = project(points)
        pu = np.clip((up_ * scale + res / 2).astype(int), 0, res - 1)
        pv = np.clip((vp * scale + res / 2).astype(int), 0, res - 1)
        seen |= zp <= depth[pv * res + pu] + tol
    return seen


def make_scene(body_points: np.ndarray, s: SynthSettings, rng: np.random.Generator) -> dict:
    """The static scene of a sequence: floor square and boxes (centres, half sizes)."""
    c = body_points.mean(0)
    boxes = []
    for _ in range(s.clutter):
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(2.0, 3.5)
        h = rng.uniform(0.15, 0.5, 3)
        boxes.append((np.array([c[0] + r * np.cos(a), c[1] + r * np.sin(a), h[2]]), h))
    return {"center": c, "boxes": boxes}


def scene_points(scene: dict, s: SynthSettings, rng: np.random.Generator) -> np.ndarray:
    """One frame's floor and box points (fresh samples every frame, like a sensor)."""
    out = [np.zeros((0, 3))]
    c = scene["center"]
    if s.floor:
        k = max(1, s.points // 2)
        out.append(np.stack([c[0] + rng.uniform(-2, 2, k), c[1] + rng.uniform(-2, 2, k), np.zeros(k)], -1))
    for center, h in scene["boxes"]:
        k = max(1, s.points // 10)
        q = rng.uniform(-1, 1, (k, 3))
        axis = rng.integers(0, 3, k)
        q[np.arange(k), axis] = np.sign(q[np.arange(k), axis])  # onto a face
        out.append(center + q * h)
    return np.concatenate(out).astype(np.float32)


def synthesize(motion: Motion, body: BodyModel, s: SynthSettings) -> tuple[PointCloudSequence, dict]:
    """Point clouds at ``s.fps`` and the 30-fps ground truth of the same window.

    Returns:
        (sequence, ground_truth dict of arrays ready for ``np.savez``).
    """
    if s.points < 1:
        raise PrimocapError(f"--points must be >= 1, got {s.points}")
    if not 0 <= s.outliers < 1:
        raise PrimocapError(f"--outliers is a fraction in [0, 1), got {s.outliers}")
    if s.noise_mm < 0 or s.views < 0 or s.depth_cameras < 0:
        raise PrimocapError("--noise-mm, --views and --depth-cameras must be >= 0")
    if s.shape:
        motion = reshaped(motion, body, s.shape, s.seed)
    t_in = window_timestamps(motion, s.fps, s.start, s.duration)
    if len(t_in) < 2:
        raise PrimocapError(f"the window holds {len(t_in)} frame at {s.fps} fps; make it longer or raise --fps")
    m_in = motion.interpolate(t_in)
    verts, _ = decode_vertices(body, m_in)
    faces = body.faces()
    g = torch.Generator().manual_seed(int(s.seed))
    rng = np.random.default_rng(int(s.seed))
    clouds = []
    over = 4 if s.views else 1
    scene = make_scene(verts.reshape(-1, 3).numpy(), s, np.random.default_rng([int(s.seed), 17]))
    for t in range(len(t_in)):
        pts = sample_surface(verts[t : t + 1], faces, s.points * over, generator=g)[0].numpy()
        if s.views:
            dense = sample_surface(verts[t : t + 1], faces, 20000, generator=g)[0].numpy()
            center = dense.mean(0)
            cams = camera_positions(s.views, center)
            vis = visible_mask(pts, dense, cams)
            pts = pts[vis][: s.points]
        if s.floor or s.clutter:
            pts = np.concatenate([pts, scene_points(scene, s, rng)])
        if s.noise_mm > 0:
            pts = pts + rng.normal(0, s.noise_mm / 1000.0, pts.shape)
        if s.outliers > 0 and len(pts):
            k = int(round(s.outliers * len(pts)))
            lo, hi = pts.min(0) - 0.3, pts.max(0) + 0.3
            idx = rng.choice(len(pts), k, replace=False)
            pts[idx] = rng.uniform(lo, hi, (k, 3))
        clouds.append(pts.astype(np.float32))
    seq = sequence_from_arrays(clouds, t_in, source=f"synth:{motion.source}")
    t_gt = window_timestamps(motion, GT_FPS, s.start, s.duration)
    m_gt = motion.interpolate(t_gt)
    v_gt, j_gt = decode_vertices(body, m_gt)
    gt = ground_truth_arrays(m_gt, v_gt.numpy(), j_gt.numpy(), body)
    gt["input_timestamps"] = t_in
    gt["synth_settings"] = np.array(str(vars(s)))
    return seq, gt


ADULT_AGE = (0.5, 1.0)  # Anny's age phenotype range drawn by --shape random


def random_adult_phenotypes(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Anny phenotypes as ``--shape random`` draws them: each uniform in [0.05, 0.95], the age an
    adult's; (6,), or (size, 6)."""
    from primocap.body.anny import PHENOTYPE_LABELS

    phen = rng.uniform(0.05, 0.95, (len(PHENOTYPE_LABELS),) if size is None else (size, len(PHENOTYPE_LABELS)))
    phen[..., PHENOTYPE_LABELS.index("age")] = rng.uniform(*ADULT_AGE, size)
    return phen


def parse_shape(spec: str) -> dict[str, float] | None:
    """``"weight=0.9,height=0.2"`` -> ``{"weight": 0.9, "height": 0.2}``: Anny phenotypes in [0, 1]
    (``"random"`` -> None: drawn later). Raises :class:`PrimocapError` naming the bad part."""
    from primocap.body.anny import PHENOTYPE_LABELS

    if spec.strip().lower() == "random":
        return None
    out = {}
    for part in spec.split(","):
        name, _, val = part.partition("=")
        name = name.strip().lower()
        if name not in PHENOTYPE_LABELS:
            raise PrimocapError(
                f"--shape: unknown phenotype {name!r}; choose from {', '.join(PHENOTYPE_LABELS)} (or 'random')"
            )
        try:
            v = float(val)
        except ValueError:
            raise PrimocapError(f"--shape: {name} needs a value in [0, 1], got {val.strip()!r}") from None
        if not 0.0 <= v <= 1.0:
            raise PrimocapError(f"--shape: {name} must be in [0, 1], got {v}")
        out[name] = v
    return out


def reshaped(motion: Motion, body: BodyModel, spec: str, seed: int = 0) -> Motion:
    """``motion`` on the body shape ``spec`` (see :attr:`SynthSettings.shape`)."""
    from dataclasses import replace

    from primocap.body.anny import PHENOTYPE_LABELS, beta_to_phenotype, phenotype_to_beta
    from primocap.data.retarget import ground_offset

    if body.shape_dim != len(PHENOTYPE_LABELS) or not body.body_id.startswith("anny"):
        raise PrimocapError(f"--shape sets Anny phenotypes; the body is {body.body_id}")
    phen = beta_to_phenotype(torch.as_tensor(motion.shape, dtype=torch.float64)).numpy()
    values = parse_shape(spec)
    if values is None:
        phen = random_adult_phenotypes(np.random.default_rng([int(seed), 31]))
    else:
        for name, v in values.items():
            phen[PHENOTYPE_LABELS.index(name)] = v
    beta = phenotype_to_beta(torch.as_tensor(phen)).float()
    old = float(body.leg_length(torch.as_tensor(motion.shape, dtype=torch.float32)[None])[0])
    new = float(body.leg_length(beta[None])[0])
    m = replace(motion, shape=beta.numpy(), trans=(motion.trans * (new / old)).astype(np.float32))
    m.trans[:, 2] -= ground_offset(body, m)
    return m


DEPTH_SAMPLES = 100_000  # surface samples per frame splatted into each depth image


def synthesize_depth(motion: Motion, body: BodyModel, s: SynthSettings):
    """Depth images of the body (and, with ``s.floor``, the floor) at the input timestamps from
    ``s.depth_cameras`` cameras on a 3 m circle, 1.2 m high, looking at the subject's mean
    position 1 m above the ground.

    Returns (timestamps (T,), [(DepthCamera, [T depth frames (H, W) metres])])."""
    from primocap.io.depth import look_at, render_depth

    if s.depth_cameras < 1:
        raise PrimocapError(f"--depth-cameras must be >= 1 here, got {s.depth_cameras}")
    if s.shape:
        motion = reshaped(motion, body, s.shape, s.seed)
    t_in = window_timestamps(motion, s.fps, s.start, s.duration)
    verts, _ = decode_vertices(body, motion.interpolate(t_in))
    center = verts.reshape(-1, 3).mean(0).numpy()
    target = np.array([center[0], center[1], 1.0])
    cams = [look_at(p, target) for p in camera_positions(s.depth_cameras, center)]
    g = torch.Generator().manual_seed(int(s.seed) + 1)
    rng = np.random.default_rng([int(s.seed), 23])
    frames = [[] for _ in cams]
    for t in range(len(t_in)):
        dense = sample_surface(verts[t : t + 1], body.faces(), DEPTH_SAMPLES, generator=g)[0].numpy()
        if s.floor:  # the floor square of ``scene_points``, densely, seen by the cameras too
            k = 4 * DEPTH_SAMPLES
            floor = np.stack([center[0] + rng.uniform(-2, 2, k), center[1] + rng.uniform(-2, 2, k), np.zeros(k)], -1)
            dense = np.concatenate([dense, floor])
        for k, cam in enumerate(cams):
            frames[k].append(render_depth(cam, dense, radius_px=0))
    return t_in, [(cam, f) for cam, f in zip(cams, frames)]


def ground_truth_arrays(m: Motion, vertices: np.ndarray, joints: np.ndarray, body: BodyModel) -> dict:
    return dict(
        timestamps=m.timestamps,
        mocap_framerate=np.array(GT_FPS),
        rotations=m.rotations,
        trans=m.trans,
        shape=m.shape,
        poses=m.axis_angle(),
        body_model=np.array(m.body_id),
        joint_names=np.array(m.joint_names),
        vertices=vertices.astype(np.float32),
        joints=joints.astype(np.float32),
        faces=body.faces().numpy().astype(np.int32),
        source=np.array(m.source),
        licence=np.array(m.licence),
    )


def write_synth(out: str | Path, seq: PointCloudSequence, gt: dict, force: bool = False, depth=None) -> Path:
    """Write DIR in the input format (per-frame PLY + timestamps.txt) plus ``ground_truth.npz``,
    and ``depth`` (:func:`synthesize_depth`'s output) as DIR/depth/camera_K, atomically."""
    from primocap.io.depth import write_depth_folder

    out = check_output_path(out, force)
    with atomic_path(out, force=True) as tmp:
        write_sequence(tmp, seq, format="ply")
        if depth is not None:
            t_in, cams = depth
            for k, (cam, frames) in enumerate(cams):
                write_depth_folder(tmp / "depth" / f"camera_{k}", cam, frames, t_in)
        with open(tmp / "ground_truth.npz", "wb") as f:
            np.savez_compressed(f, **gt)
        (tmp / "LICENCE.txt").write_text(f"Derived from {gt['source']}\nLicence: {gt['licence']}\n")
    return out

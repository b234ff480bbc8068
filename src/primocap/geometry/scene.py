"""Scene clean-up for captured clouds: the ground plane and points far from the person.

Real sensors see more than the person: the floor under them (a depth camera always does) and
the room around them. :func:`clean_scene` finds a dominant ground plane over the whole sequence
(RANSAC on points pooled from many frames: the floor is static), drops the points on it or
below it, then per frame keeps the cluster of points that is the person (single-linkage
clustering at ``link_m``; the largest cluster that is not wall-sized) and drops the rest.

A clean cloud of a person comes through untouched: a plane is only taken for the floor when
it holds at least ``min_floor_fraction`` of the pooled points and its inliers span at least
``min_floor_extent_m`` in two directions (no part of a body does), and the person's own points
are one cluster at the default linkage, down to ~100 points per frame.

The floor also gives the up direction (its normal, towards the person) and the ground height.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Plane:
    """Points x with ``normal . x = offset`` (``normal`` unit, pointing to the person's side)."""

    normal: np.ndarray
    offset: float

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (metres) of (N, 3) points, positive on the person's side."""
        return points @ self.normal - self.offset

    def turned(self, Q: np.ndarray) -> Plane:
        """The same plane after every point x has become ``Q @ x`` (a rotation about the origin)."""
        return Plane(np.asarray(Q, np.float64) @ self.normal, self.offset)


@dataclass
class CleanReport:
    """What :func:`clean_scene` did: the floor found (or None), points dropped in all."""

    floor: Plane | None
    frames: dict = field(default_factory=dict)
    """frame key -> (points, dropped on the floor, dropped far from the person)."""

    @property
    def total(self) -> int:
        return sum(v[0] for v in self.frames.values())

    @property
    def dropped_floor(self) -> int:
        return sum(v[1] for v in self.frames.values())

    @property
    def dropped_far(self) -> int:
        return sum(v[2] for v in self.frames.values())

    def summary(self) -> str:
        f = (
            "no floor found"
            if self.floor is None
            else f"floor found (normal {np.round(self.floor.normal, 3).tolist()})"
        )
        return (
            f"scene clean-up: {f}; dropped {self.dropped_floor} floor and {self.dropped_far} far points "
            f"of {self.total} ({100 * (self.dropped_floor + self.dropped_far) / max(self.total, 1):.1f} %)"
        )


def fit_ground_plane(
    points: np.ndarray,
    rng: np.random.Generator,
    iters: int = 300,
    tol_m: float = 0.02,
    min_fraction: float = 0.2,
    min_extent_m: float = 1.2,
) -> Plane | None:
    """RANSAC plane on (N, 3) points; None unless it holds ``min_fraction`` of them and its inliers
    span ``min_extent_m`` along both in-plane axes (a floor, not a flat part of a body). The
    normal points to the side holding most of the other points."""
    n = len(points)
    if n < 50:
        return None
    best, best_count = None, 0
    for _ in range(iters):
        a, b, c = points[rng.choice(n, 3, replace=False)]
        nv = np.cross(b - a, c - a)
        ln = np.linalg.norm(nv)
        if ln < 1e-9:
            continue
        nv /= ln
        count = int((np.abs((points - a) @ nv) < tol_m).sum())
        if count > best_count:
            best, best_count = (nv, float(a @ nv)), count
    if best is None or best_count < min_fraction * n:
        return None
    nv, off = best
    inl = points[np.abs(points @ nv - off) < tol_m]
    # refine: least squares through the inliers
    c = inl.mean(0)
    _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
    nv = vt[2] / np.linalg.norm(vt[2])
    off = float(c @ nv)
    inl = points[np.abs(points @ nv - off) < tol_m]
    q = (inl - inl.mean(0)) @ vt[:2].T
    ext = np.percentile(q, 95, axis=0) - np.percentile(q, 5, axis=0)
    if ext.min() < min_extent_m:
        return None
    side = points @ nv - off
    if (side > tol_m).sum() < (side < -tol_m).sum():
        nv, off = -nv, -off
    return Plane(nv, off)


def person_cluster(
    points: np.ndarray, link_m: float, rng: np.random.Generator, max_points: int = 2000, max_extent_m: float = 2.5
) -> np.ndarray:
    """(N,) bool: the points of the largest single-linkage cluster (linkage ``link_m``, or three
    times the median spacing of the points where that is larger) whose horizontal extent stays
    under ``max_extent_m`` (walls and room furniture are wider; a tall person with raised arms
    is not); clustering runs on at most ``max_points`` of them, the rest follow their nearest."""
    from scipy.spatial import cKDTree

    n = len(points)
    if n == 0:
        return np.zeros(0, bool)
    sub = np.arange(n) if n <= max_points else np.sort(rng.choice(n, max_points, replace=False))
    p = points[sub]
    tree = cKDTree(p)
    # sparse clouds link further: three times the typical spacing of their points
    min_link = 3.0 * float(np.median(tree.query(p, k=2)[0][:, 1])) if len(p) > 1 else link_m
    lab, k = _clusters(p, max(link_m, min_link), min_link, max_extent_m, tree)
    sizes = np.bincount(lab, minlength=k)
    best = None
    for c in np.argsort(-sizes):
        if _width(p[lab == c]) <= max_extent_m:
            best = c
            break
    if best is None:
        best = int(np.argmax(sizes))
    _, nearest = tree.query(points)
    return lab[nearest] == best


def _width(q: np.ndarray) -> float:
    """Horizontal extent (m) of (N, 3) points: the larger of their x and y ranges."""
    return float((q[:, :2].max(0) - q[:, :2].min(0)).max())


def _clusters(p, link_m: float, min_link: float, max_extent_m: float, tree=None) -> tuple[np.ndarray, int]:
    """Single-linkage clusters of (N, 3) points at ``link_m`` -> (labels (N,), count). A cluster
    too wide for a person (a wall; or a person whom a box within the linkage joins to something
    further) is split at half the linkage, recursively while that stays above ``min_link``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = (cKDTree(p) if tree is None else tree).query_pairs(link_m, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
    k, lab = connected_components(g, directed=False)
    if link_m / 2 < min_link:
        return lab, k
    out, n = np.empty_like(lab), 0
    for c in range(k):
        idx = np.flatnonzero(lab == c)
        if len(idx) > 1 and _width(p[idx]) > max_extent_m:
            sub, kk = _clusters(p[idx], link_m / 2, min_link, max_extent_m)
            out[idx] = sub + n
            n += kk
        else:
            out[idx] = n
            n += 1
    return out, n


class SceneCleaner:
    """The clean-up fitted on a sequence (its floor), applied frame by frame (streams stay streams).

    ``cleaner(points, key)`` -> the frame's person points; what was dropped is counted in
    :attr:`report` once per ``key`` (a frame read twice counts once)."""

    def __init__(self, floor: Plane | None, floor_tol_m: float = 0.02, link_m: float = 0.5, seed: int = 0):
        self.floor, self.floor_tol_m, self.link_m, self.seed = floor, floor_tol_m, link_m, seed
        self.report = CleanReport(floor)

    @classmethod
    def fit(cls, frames: list[np.ndarray], seed: int = 0, pool_points: int = 2000, **kw) -> SceneCleaner:
        """Find the floor on (a few tens of) frames; ``kw``: ``floor_tol_m``, ``link_m``."""
        rng = np.random.default_rng(seed)
        pool = [f[rng.choice(len(f), min(len(f), pool_points), replace=False)] for f in frames if len(f)]
        floor = fit_ground_plane(np.concatenate(pool).astype(np.float64), rng) if pool else None
        return cls(floor, seed=seed, **kw)

    def __call__(self, p: np.ndarray, key=None) -> np.ndarray:
        """One frame (N, 3) -> its person points; a frame the clean-up would empty is kept whole."""
        rng = np.random.default_rng([self.seed, len(p)])
        q64 = p.astype(np.float64)
        keep = np.ones(len(p), bool) if self.floor is None else self.floor.distance(q64) > self.floor_tol_m
        near = person_cluster(q64[keep], self.link_m, rng) if keep.any() else np.zeros(0, bool)
        key = len(self.report.frames) if key is None else key
        if near.sum() == 0:
            self.report.frames[key] = (len(p), 0, 0)
            return p
        self.report.frames[key] = (len(p), int((~keep).sum()), int((~near).sum()))
        return p[keep][near]


def clean_scene(
    points: list[np.ndarray], seed: int = 0, pool_frames: int = 30, **kw
) -> tuple[list[np.ndarray], CleanReport]:
    """Drop the ground plane and the points far from the person in every frame.

    Args:
        points: T frames of (N_i, 3) points, metres.
        pool_frames: frames (evenly spread) on which the floor is fitted.
        kw: ``floor_tol_m`` (points closer to the floor than this, or below it, are dropped),
            ``link_m`` (single-linkage distance of the person cluster).
    Returns:
        (cleaned frames, :class:`CleanReport`).
    """
    c = SceneCleaner.fit([points[i] for i in pool_indices(len(points), pool_frames)], seed=seed, **kw)
    return [c(p, i) for i, p in enumerate(points)], c.report


def pool_indices(T: int, k: int) -> np.ndarray:
    """At most ``k`` frame indices evenly spread over T frames."""
    return np.unique(np.linspace(0, T - 1, min(T, k)).round().astype(int)) if T else np.zeros(0, int)


UP_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1), "-x": (-1, 0, 0), "-y": (0, -1, 0), "-z": (0, 0, -1)}


def up_rotation(up: str, floor: Plane | None) -> np.ndarray:
    """(3, 3) rotation taking the input frame to primocap's (Z up): ``up`` names the input axis
    that points up, or ``auto``: the floor's normal where a floor was found, else +z."""
    from primocap.errors import PrimocapError

    up = up.lower().lstrip("+")
    if up == "auto":
        a = np.array([0.0, 0.0, 1.0]) if floor is None else np.asarray(floor.normal, np.float64)
    elif up in UP_AXES:
        a = np.asarray(UP_AXES[up], np.float64)
    else:
        raise PrimocapError(f"--up must be auto or one of {', '.join(UP_AXES)}, got {up!r}")
    return rotation_onto_z(a)


def rotation_onto_z(a: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto +z (a half turn about x for -z)."""
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(a, z), float(a @ z)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)

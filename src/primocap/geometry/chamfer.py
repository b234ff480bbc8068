"""The Chamfer distance: **the** definition for the whole project (capture fits it,
evaluation reports it; :mod:`primocap.evaluate.metrics` re-exports it).

Chamfer distance (CD)
---------------------
For one frame with point set ``P`` (the input point cloud) and surface sample set ``Q``
(points sampled on the mesh surface, or the mesh vertices)::

    CD(P, Q) = ( mean_{p in P} min_{q in Q} |p - q|  +  mean_{q in Q} min_{p in P} |q - p| ) / 2

with ``|.|`` the Euclidean norm, **not squared**, so CD is in metres (the package unit).
A sequence's CD is the **mean over frames** of the per-frame CD (every frame weighs the same,
whatever its number of points). The ``*_mm`` helpers report the same quantity in
millimetres as plain Python floats (or NumPy arrays per frame), without gradients.

With ``directions="points_to_surface"`` (resp. ``"surface_to_points"``) only the first
(resp. second) mean is kept, *not* halved. Robust variants replace the per-direction mean:

- ``robust=dict(kind="trim", keep=0.9)``: per frame and per direction, only the
  ``k = ceil(keep * n)`` smallest nearest-neighbour distances are averaged (still metres);
- ``robust=dict(kind="huber", delta=0.02)``: each nearest-neighbour distance ``d`` is replaced
  by the Huber penalty ``0.5 d^2`` if ``d <= delta`` else ``delta (d - delta / 2)``, ``delta``
  in metres; the result is then in **square metres**, not a distance (``chamfer_mm`` refuses it).

Gradients: nearest neighbours are found without gradients; distances are then recomputed in
torch on the matched pairs, so gradients flow to both the points and the surface samples (the
gradient of a min is the gradient at its argmin pair). Coincident pairs have distance exactly
0 and a zero (finite) gradient.

Empty frames (0 points or 0 surface samples) raise :class:`~primocap.errors.PrimocapError`
naming the frame: they are never silently skipped.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from primocap.errors import PrimocapError

__all__ = [
    "PointTrees",
    "nearest_neighbors_kdtree",
    "nearest_pairs",
    "chamfer_distance",
    "chamfer_mm",
    "safe_norm",
    "to_tensor",
]

# distance-matrix entries per chunk of frames in the dense path (CPU prefers cache-sized chunks)
_DENSE_MAX_ELEMENTS = {"cuda": 2**26, "cpu": 2**22}


def safe_norm(diff: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dim; exactly 0 with zero gradient where ``diff == 0``.

    (The double ``where`` keeps ``sqrt`` away from 0 so no NaN gradient can appear; it is the
    exact-valued form of ``sqrt(sum sq + eps)``.)
    """
    sq = (diff * diff).sum(dim=-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def _shape(x: Any) -> str:
    shape = getattr(x, "shape", None)
    return str(tuple(shape)) if shape is not None else type(x).__name__


def to_tensor(x: Any, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x
    elif isinstance(x, np.ndarray):
        t = torch.from_numpy(x)
    else:
        raise PrimocapError(f"{name} must be a torch tensor or numpy array, got {type(x).__name__}")
    if not t.dtype.is_floating_point:
        raise PrimocapError(f"{name} must be floating point, got dtype {t.dtype}")
    return t


# --------------------------------------------------------------------------------------------
# nearest neighbours


def nearest_neighbors_kdtree(
    src: torch.Tensor | np.ndarray,
    dst: torch.Tensor | np.ndarray,
    workers: int = 1,
) -> tuple[torch.Tensor, torch.Tensor] | tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour in ``dst`` of every point of ``src`` (scipy ``cKDTree``).

    Args:
        src: ``(N, 3)`` query points, metres.
        dst: ``(M, 3)`` reference points, metres, ``M >= 1``.
        workers: threads for the query (``-1``: all cores).

    Returns:
        ``(idx, dist)``: ``idx`` ``(N,)`` indices into ``dst`` and ``dist`` ``(N,)`` Euclidean
        distances (not squared, metres). Torch tensors (long / ``src.dtype``, on ``src``'s
        device, no gradient) when ``src`` is a tensor, else NumPy ``int64`` / ``float64``.
    """
    src_np = src.detach().cpu().numpy() if isinstance(src, torch.Tensor) else np.asarray(src)
    dst_np = dst.detach().cpu().numpy() if isinstance(dst, torch.Tensor) else np.asarray(dst)
    if src_np.ndim != 2 or src_np.shape[1] != 3 or dst_np.ndim != 2 or dst_np.shape[1] != 3:
        raise PrimocapError(
            f"nearest_neighbors_kdtree needs src (N, 3) and dst (M, 3), got {src_np.shape} and {dst_np.shape}"
        )
    if dst_np.shape[0] == 0:
        raise PrimocapError("nearest_neighbors_kdtree: dst has 0 points")
    if src_np.shape[0] == 0:
        idx, dist = np.zeros(0, np.int64), np.zeros(0, np.float64)
    else:
        dist, idx = cKDTree(dst_np).query(src_np, k=1, workers=workers)
        idx = idx.astype(np.int64, copy=False)
    if isinstance(src, torch.Tensor):
        return (
            torch.from_numpy(idx).to(src.device),
            torch.from_numpy(np.asarray(dist)).to(device=src.device, dtype=src.dtype),
        )
    return idx, np.asarray(dist, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# input normalisation


def _as_padded(x: Any, lengths: Any, name: str) -> tuple[torch.Tensor, list[int]]:
    """-> padded ``(T, Nmax, 3)`` (padding zeroed) and the list of ``T`` lengths."""
    if isinstance(x, (list, tuple)):
        if lengths is not None:
            raise PrimocapError(f"{name} is a list of frames: do not also pass its lengths")
        if len(x) == 0:
            raise PrimocapError(f"{name} has 0 frames")
        frames = [to_tensor(f, f"{name}[{t}]") for t, f in enumerate(x)]
        for t, f in enumerate(frames):
            if f.ndim != 2 or f.shape[1] != 3:
                raise PrimocapError(f"{name}[{t}] must have shape (N, 3), got {tuple(f.shape)}")
        devices = {f.device for f in frames}
        if len(devices) > 1:
            raise PrimocapError(f"{name}: frames are on different devices {sorted(map(str, devices))}")
        dtype = frames[0].dtype
        for f in frames[1:]:
            dtype = torch.promote_types(dtype, f.dtype)
        frames = [f.to(dtype) for f in frames]
        lens = [int(f.shape[0]) for f in frames]
        padded = torch.nn.utils.rnn.pad_sequence(frames, batch_first=True)  # (T, Nmax, 3)
    else:
        padded = to_tensor(x, name)
        if padded.ndim != 3 or padded.shape[-1] != 3:
            raise PrimocapError(
                f"{name} must be a list of (N_t, 3) frames or a padded (T, N, 3) tensor, got {_shape(x)}"
            )
        T, N = padded.shape[0], padded.shape[1]
        if T == 0:
            raise PrimocapError(f"{name} has 0 frames")
        if lengths is None:
            lens = [N] * T
        else:
            if isinstance(lengths, (torch.Tensor, np.ndarray)):
                lens_list = (
                    np.asarray(lengths.detach().cpu() if isinstance(lengths, torch.Tensor) else lengths)
                    .reshape(-1)
                    .tolist()
                )
            else:
                lens_list = list(lengths)
            if len(lens_list) != T:
                raise PrimocapError(
                    f"lengths for {name} has {len(lens_list)} entries but {name} has {T} frames "
                    f"(shape {tuple(padded.shape)})"
                )
            lens = []
            for t, n in enumerate(lens_list):
                if float(n) != int(n) or not 0 <= int(n) <= N:
                    raise PrimocapError(f"lengths for {name}: frame {t} has length {n}, outside [0, {N}]")
                lens.append(int(n))
            if any(n < N for n in lens):
                ar = torch.arange(N, device=padded.device)
                mask = ar[None, :] < torch.tensor(lens, device=padded.device)[:, None]
                padded = torch.where(mask[..., None], padded, torch.zeros((), dtype=padded.dtype, device=padded.device))
    for t, n in enumerate(lens):
        if n == 0:
            raise PrimocapError(
                f"frame {t}: {name} has 0 points (empty frames are never skipped; drop the frame "
                "from both inputs explicitly if that is intended)"
            )
    if not bool(torch.isfinite(padded.detach().abs().amax())):  # one reduction; the frame only on failure
        finite = torch.isfinite(padded).all(dim=-1).all(dim=-1)
        t = int((~finite).nonzero()[0, 0])
        raise PrimocapError(f"frame {t}: {name} has non-finite coordinates (NaN or inf)")
    return padded, lens


def _parse_robust(robust: dict | None) -> tuple[str | None, float]:
    if robust is None:
        return None, 0.0
    if not isinstance(robust, dict) or "kind" not in robust:
        raise PrimocapError(
            f"robust must be None, dict(kind='trim', keep=...) or dict(kind='huber', delta=...), got {robust!r}"
        )
    kind = robust["kind"]
    extra = set(robust) - {"kind", "keep", "delta"}
    if kind == "trim":
        extra |= {"delta"} & set(robust)
        keep = float(robust.get("keep", 0.9))
        if not 0.0 < keep <= 1.0:
            raise PrimocapError(f"robust trim: keep must be in (0, 1], got {keep}")
        param = keep
    elif kind == "huber":
        extra |= {"keep"} & set(robust)
        delta = float(robust.get("delta", 0.02))
        if not delta > 0.0:
            raise PrimocapError(f"robust huber: delta must be > 0 (metres), got {delta}")
        param = delta
    else:
        raise PrimocapError(f"robust kind must be 'trim' or 'huber', got {kind!r}")
    if extra:
        raise PrimocapError(f"robust {kind}: unknown keys {sorted(extra)}")
    return kind, param


def _trim_count(keep: float, n: int) -> int:
    return max(1, min(n, math.ceil(keep * n - 1e-9)))


def _reduce_direction(d: torch.Tensor, lens: list[int], kind: str | None, param: float) -> torch.Tensor:
    """``d`` ``(T, N)`` nearest-neighbour distances (padding arbitrary) -> ``(T,)``."""
    T, N = d.shape
    ar = torch.arange(N, device=d.device)
    lens_t = torch.tensor(lens, device=d.device)
    if kind == "trim":
        counts = [_trim_count(param, n) for n in lens]
        inf = torch.full((), float("inf"), dtype=d.dtype, device=d.device)
        srt = torch.where(ar[None, :] < lens_t[:, None], d, inf).sort(dim=1).values
        k_t = torch.tensor(counts, device=d.device)
        keep = ar[None, :] < k_t[:, None]
        return torch.where(keep, srt, torch.zeros_like(srt)).sum(dim=1) / k_t.to(d.dtype)
    if kind == "huber":
        d = torch.where(d <= param, 0.5 * d * d, param * (d - 0.5 * param))
    mask = ar[None, :] < lens_t[:, None]
    return torch.where(mask, d, torch.zeros_like(d)).sum(dim=1) / lens_t.to(d.dtype)


def _gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x ``(T, M, 3)``, idx ``(T, N)`` -> ``(T, N, 3)``."""
    return torch.gather(x, 1, idx.unsqueeze(-1).expand(-1, -1, 3))


def _nn_kdtree(
    P: torch.Tensor,
    lp: list[int],
    Q: torch.Tensor,
    lq: list[int],
    need_pq: bool,
    need_qp: bool,
    workers: int,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    # in float64 once for all frames: the trees compute in it, and they convert slower one by one
    P_np = P.detach().cpu().numpy().astype(np.float64)
    Q_np = Q.detach().cpu().numpy().astype(np.float64)
    T = P_np.shape[0]
    idx_pq = np.zeros(P_np.shape[:2], np.int64) if need_pq else None
    idx_qp = np.zeros(Q_np.shape[:2], np.int64) if need_qp else None

    def frame(t: int) -> None:  # each frame writes its own rows; cKDTree releases the GIL
        p, q = P_np[t, : lp[t]], Q_np[t, : lq[t]]
        # trees queried once: split at the midpoint, which builds faster than the median (same exact pairs)
        if need_pq:
            idx_pq[t, : lp[t]] = cKDTree(q, balanced_tree=False).query(p, k=1)[1]
        if need_qp:
            idx_qp[t, : lq[t]] = cKDTree(p, balanced_tree=False).query(q, k=1)[1]

    _per_frame(frame, T, workers)
    dev = P.device
    return (
        None if idx_pq is None else torch.from_numpy(idx_pq).to(dev),
        None if idx_qp is None else torch.from_numpy(idx_qp).to(dev),
    )


def _per_frame(frame, T: int, workers: int) -> None:
    """``frame(t)`` for every frame ``t < T``, on ``workers`` threads (-1: all cores)."""
    threads = min(T, (os.cpu_count() or 1) if workers < 0 else workers)
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(frame, range(T)))
    else:
        for t in range(T):
            frame(t)


def _nn_dense(
    P: torch.Tensor,
    lp: list[int],
    Q: torch.Tensor,
    lq: list[int],
    need_pq: bool,
    need_qp: bool,
    chunk_frames: int | None,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    T, N, _ = P.shape
    M = Q.shape[1]
    if chunk_frames is None:
        budget = _DENSE_MAX_ELEMENTS["cuda" if P.device.type == "cuda" else "cpu"]
        chunk_frames = max(1, budget // max(1, N * M))
    if chunk_frames < 1:
        raise PrimocapError(f"dense_chunk_frames must be >= 1, got {chunk_frames}")
    dev = P.device
    ar_p, ar_q = torch.arange(N, device=dev), torch.arange(M, device=dev)
    mp = ar_p[None, :] < torch.tensor(lp, device=dev)[:, None]  # (T, N)
    mq = ar_q[None, :] < torch.tensor(lq, device=dev)[:, None]  # (T, M)
    ragged_p, ragged_q = min(lp) < N, min(lq) < M
    out_pq, out_qp = [], []
    with torch.no_grad():
        for s in range(0, T, chunk_frames):
            e = min(T, s + chunk_frames)
            D = torch.cdist(P[s:e].detach(), Q[s:e].detach())  # (c, N, M)
            if ragged_p:
                D.masked_fill_(~mp[s:e, :, None], float("inf"))
            if ragged_q:
                D.masked_fill_(~mq[s:e, None, :], float("inf"))
            if need_pq:
                out_pq.append(D.min(dim=2).indices)  # min is faster than argmin on CPU
            if need_qp:
                out_qp.append(D.min(dim=1).indices)
            del D
    return (torch.cat(out_pq) if need_pq else None, torch.cat(out_qp) if need_qp else None)


# --------------------------------------------------------------------------------------------
# Chamfer


def chamfer_distance(
    points: Sequence[torch.Tensor] | torch.Tensor,
    surface: Sequence[torch.Tensor] | torch.Tensor,
    *,
    lengths: Sequence[int] | torch.Tensor | None = None,
    surface_lengths: Sequence[int] | torch.Tensor | None = None,
    method: str = "auto",
    reduction: str = "mean",
    directions: str = "both",
    robust: dict | None = None,
    workers: int = 1,
    dense_chunk_frames: int | None = None,
    points_weight: float = 0.5,
    pairs: tuple[torch.Tensor | None, torch.Tensor | None] | None = None,
) -> torch.Tensor:
    """Chamfer distance between point clouds and surface samples (definition: module docstring).

    Args:
        points: the input clouds ``P``: a list of ``T`` tensors ``(N_t, 3)``, or a padded
            ``(T, N, 3)`` tensor with ``lengths``. Metres.
        surface: the surface samples ``Q`` (or mesh vertices): ``(T, M, 3)`` with optional
            ``surface_lengths``, or a list of ``T`` tensors ``(M_t, 3)``. Metres.
        lengths: ``(T,)`` valid points per frame of a padded ``points`` (default: all ``N``).
        surface_lengths: ``(T,)`` valid samples per frame of a padded ``surface``.
        method: ``"kdtree"`` (scipy cKDTree on detached CPU copies, one tree per frame and
            direction), ``"dense"`` (``torch.cdist`` on padded tensors, chunked over frames to
            about ``2**26`` matrix entries per chunk on CUDA, ``2**22`` on CPU; for GPU) or
            ``"auto"`` (dense when the tensors are on CUDA, else kdtree). Both give the same
            value and gradients, up to ties between neighbours (in float32 the dense argmin
            can pick a neighbour within round-off of the nearest; distances are always
            recomputed exactly on the chosen pairs).
        reduction: ``"mean"`` -> scalar mean over frames; ``"none"`` -> ``(T,)`` per frame.
        directions: ``"both"`` (the symmetric CD, halved sum), ``"points_to_surface"`` or
            ``"surface_to_points"`` (one mean, not halved).
        robust: ``None``, ``dict(kind="trim", keep=0.9)`` (average the ``ceil(keep * n)``
            smallest distances per frame and direction; metres) or
            ``dict(kind="huber", delta=0.02)`` (Huber penalty, delta in metres; result in
            square metres).
        workers: threads of the kdtree method, each building and querying the trees of a
            share of the frames (``-1``: all cores; the result does not depend on it).
        dense_chunk_frames: frames per cdist chunk (dense method; default from the budget).
        points_weight: with ``directions="both"``, the weight ``w`` of the points-to-surface
            mean, the surface-to-points mean getting ``1 - w``; in (0, 1). The default 0.5 is
            the symmetric CD (the halved sum).
        pairs: ``(idx_pq, idx_qp)`` from :func:`nearest_pairs` on earlier positions of the same
            points and samples: the neighbour search is skipped and the distances are taken on
            these pairs (an upper bound of the Chamfer that tends to it as the positions
            converge, as in ICP with correspondences kept for a few steps). ``None``: search.

    Returns:
        Scalar ``()`` or ``(T,)`` tensor in metres (not squared; square metres for huber), in
        the promoted dtype of the inputs, differentiable with respect to ``points`` and
        ``surface`` (gradient of each min taken at its argmin pair).

    Raises:
        PrimocapError: bad shapes, mismatched frame counts or devices, non-finite values, or a
            frame with 0 points / 0 surface samples (named by index).
    """
    if reduction not in ("mean", "none"):
        raise PrimocapError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    _check_search(directions, method, workers)
    if not 0.0 < points_weight < 1.0:
        raise PrimocapError(f"points_weight must be in (0, 1), got {points_weight}")
    kind, param = _parse_robust(robust)

    P, lp, Q, lq = _as_padded_pair(points, lengths, surface, surface_lengths)
    need_pq, need_qp = _needs(directions)
    if pairs is None:
        idx_pq, idx_qp = _search(P, lp, Q, lq, need_pq, need_qp, method, workers, dense_chunk_frames)
    else:
        idx_pq, idx_qp = _check_pairs(pairs, P, Q, need_pq, need_qp)

    terms = []
    if need_pq:
        d_p = safe_norm(P - _gather_points(Q, idx_pq))  # (T, N)
        terms.append(_reduce_direction(d_p, lp, kind, param))
    if need_qp:
        d_q = safe_norm(Q - _gather_points(P, idx_qp))  # (T, M)
        terms.append(_reduce_direction(d_q, lq, kind, param))
    per_frame = terms[0] if len(terms) == 1 else points_weight * terms[0] + (1 - points_weight) * terms[1]
    return per_frame.mean() if reduction == "mean" else per_frame


def _as_padded_pair(points, lengths, surface, surface_lengths):
    """Both inputs padded (:func:`_as_padded`), checked to match in frames and device, in their
    promoted dtype -> ``(P, lp, Q, lq)``."""
    P, lp = _as_padded(points, lengths, "points")
    Q, lq = _as_padded(surface, surface_lengths, "surface")
    if P.shape[0] != Q.shape[0]:
        raise PrimocapError(
            f"points has {P.shape[0]} frames (shape {tuple(P.shape)}) but surface has "
            f"{Q.shape[0]} (shape {tuple(Q.shape)})"
        )
    if P.device != Q.device:
        raise PrimocapError(f"points are on {P.device} but surface is on {Q.device}")
    dtype = torch.promote_types(P.dtype, Q.dtype)
    return P.to(dtype), lp, Q.to(dtype), lq


def _needs(directions: str) -> tuple[bool, bool]:
    """Whether ``directions`` needs the points-to-surface and the surface-to-points pairs."""
    return directions in ("both", "points_to_surface"), directions in ("both", "surface_to_points")


def _check_search(directions: str, method: str, workers: int) -> None:
    if directions not in ("both", "points_to_surface", "surface_to_points"):
        raise PrimocapError(
            f"directions must be 'both', 'points_to_surface' or 'surface_to_points', got {directions!r}"
        )
    if method not in ("auto", "kdtree", "dense"):
        raise PrimocapError(f"method must be 'auto', 'kdtree' or 'dense', got {method!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or not (workers >= 1 or workers == -1):
        raise PrimocapError(f"workers must be a positive int or -1 (all cores), got {workers!r}")


def _search(P, lp, Q, lq, need_pq, need_qp, method, workers, dense_chunk_frames):
    if method == "auto":
        method = "dense" if P.device.type == "cuda" else "kdtree"
    if method == "kdtree":
        return _nn_kdtree(P, lp, Q, lq, need_pq, need_qp, workers)
    return _nn_dense(P, lp, Q, lq, need_pq, need_qp, dense_chunk_frames)


def _check_pairs(pairs, P: torch.Tensor, Q: torch.Tensor, need_pq: bool, need_qp: bool):
    if not isinstance(pairs, (tuple, list)) or len(pairs) != 2:
        raise PrimocapError("pairs must be the (idx_pq, idx_qp) tuple returned by nearest_pairs")
    for name, idx, need, src, dst in (("idx_pq", pairs[0], need_pq, P, Q), ("idx_qp", pairs[1], need_qp, Q, P)):
        if not need:
            continue
        if not isinstance(idx, torch.Tensor) or tuple(idx.shape) != tuple(src.shape[:2]):
            got = tuple(idx.shape) if isinstance(idx, torch.Tensor) else type(idx).__name__
            raise PrimocapError(
                f"pairs: {name} must be a {tuple(src.shape[:2])} index tensor for these inputs, got {got} "
                "(were the pairs found for other points, samples or directions?)"
            )
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= dst.shape[1]):
            raise PrimocapError(f"pairs: {name} has indices outside [0, {dst.shape[1]})")
    return (pairs[0] if need_pq else None), (pairs[1] if need_qp else None)


def nearest_pairs(
    points: Sequence[torch.Tensor] | torch.Tensor,
    surface: Sequence[torch.Tensor] | torch.Tensor,
    *,
    lengths: Sequence[int] | torch.Tensor | None = None,
    surface_lengths: Sequence[int] | torch.Tensor | None = None,
    method: str = "auto",
    directions: str = "both",
    workers: int = 1,
    dense_chunk_frames: int | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The nearest-neighbour pairs behind :func:`chamfer_distance` (same arguments), to be
    passed back to it as ``pairs`` while the points and samples move little.

    Returns:
        ``(idx_pq, idx_qp)``: ``idx_pq`` ``(T, N)`` index into the padded surface of each
        point's nearest sample, ``idx_qp`` ``(T, M)`` index into the padded points of each
        sample's nearest point (long, no gradient; ``None`` for a direction not asked for;
        padding entries arbitrary).
    """
    _check_search(directions, method, workers)
    P, lp, Q, lq = _as_padded_pair(points, lengths, surface, surface_lengths)
    return _search(P, lp, Q, lq, *_needs(directions), method, workers, dense_chunk_frames)


class PointTrees:
    """k-d trees of fixed point clouds, one per frame, built once: the surface-to-points pairs of
    a fit whose points do not move (the ``idx_qp`` of :func:`nearest_pairs`, without rebuilding
    the points' trees at every step).

    Args:
        points: the clouds ``P``: a list of ``T`` tensors ``(N_t, 3)``, or a padded ``(T, N, 3)``
            tensor with ``lengths`` (default: all ``N``). Metres, CPU.
    """

    def __init__(self, points: Sequence[torch.Tensor] | torch.Tensor, lengths: Sequence[int] | None = None):
        P, lp = _as_padded(points, lengths, "points")
        P_np = P.detach().cpu().numpy().astype(np.float64)
        self.device = P.device
        self.trees = [cKDTree(P_np[t, : lp[t]]) for t in range(P.shape[0])]

    def nearest(
        self,
        surface: Sequence[torch.Tensor] | torch.Tensor,
        surface_lengths: Sequence[int] | None = None,
        workers: int = 1,
    ) -> torch.Tensor:
        """-> ``(T, M)`` long: index into the padded points of each surface sample's nearest
        point (padding entries 0), as ``nearest_pairs(points, surface)[1]``."""
        _check_search("surface_to_points", "kdtree", workers)
        Q, lq = _as_padded(surface, surface_lengths, "surface")
        if Q.shape[0] != len(self.trees):
            raise PrimocapError(f"surface has {Q.shape[0]} frames but the trees hold {len(self.trees)}")
        Q_np = Q.detach().cpu().numpy().astype(np.float64)
        idx = np.zeros(Q_np.shape[:2], np.int64)

        def frame(t: int) -> None:  # each frame writes its own row; cKDTree releases the GIL
            idx[t, : lq[t]] = self.trees[t].query(Q_np[t, : lq[t]], k=1)[1]

        _per_frame(frame, len(self.trees), workers)
        return torch.from_numpy(idx).to(self.device)


def chamfer_mm(
    points: Sequence[torch.Tensor] | torch.Tensor,
    surface: Sequence[torch.Tensor] | torch.Tensor,
    *,
    per_frame: bool = False,
    **kwargs: Any,
) -> float | np.ndarray:
    """:func:`chamfer_distance` in millimetres, without gradients.

    Args:
        points, surface: as in :func:`chamfer_distance` (metres).
        per_frame: return a ``(T,)`` float64 NumPy array of per-frame CD instead of the mean.
        **kwargs: ``lengths``, ``surface_lengths``, ``method``, ``directions``,
            ``robust`` (``trim`` only: huber is not a distance), ``workers``,
            ``dense_chunk_frames``.

    Returns:
        The mean over frames as a Python float in mm, or per-frame values in mm.
    """
    if "reduction" in kwargs:
        raise PrimocapError("chamfer_mm: use per_frame=True instead of reduction")
    robust = kwargs.get("robust")
    if isinstance(robust, dict) and robust.get("kind") == "huber":
        raise PrimocapError("chamfer_mm: the huber variant is not a distance (square metres); use chamfer_distance")
    with torch.no_grad():
        cd = chamfer_distance(points, surface, reduction="none", **kwargs)
    mm = cd.detach().cpu().double().numpy() * 1000.0
    return mm if per_frame else float(mm.mean())


# --------------------------------------------------------------------------------------------
# correspondence errors

"""Chamfer distance (kdtree == dense == naive), its gradients, robust variants, and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from primocap.errors import PrimocapError
from primocap.evaluate.metrics import (
    chamfer_distance,
    chamfer_mm,
    mpjpe,
    mpjpe_mm,
    nearest_neighbors_kdtree,
    vertex_error,
    vertex_error_mm,
)
from primocap.geometry.chamfer import PointTrees, nearest_pairs

DIRECTIONS = ("both", "points_to_surface", "surface_to_points")


# ---------------------------------------------------------------------------- naive references


def naive_nn_dists(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 full distance matrix: (min over q for each p, min over p for each q)."""
    D = np.sqrt(((p[:, None, :] - q[None, :, :]) ** 2).sum(-1))
    return D.min(axis=1), D.min(axis=0)


def naive_reduce(d: np.ndarray, robust: dict | None) -> float:
    if robust is None:
        return float(d.mean())
    if robust["kind"] == "trim":
        k = max(1, math.ceil(robust["keep"] * len(d) - 1e-9))
        return float(np.sort(d)[:k].mean())
    delta = robust["delta"]
    h = np.where(d <= delta, 0.5 * d**2, delta * (d - 0.5 * delta))
    return float(h.mean())


def naive_chamfer(P, Q, directions="both", robust=None, reduction="mean"):
    per = []
    for p, q in zip(P, Q):
        dp, dq = naive_nn_dists(np.asarray(p, np.float64), np.asarray(q, np.float64))
        a, b = naive_reduce(dp, robust), naive_reduce(dq, robust)
        per.append({"both": 0.5 * (a + b), "points_to_surface": a, "surface_to_points": b}[directions])
    per = np.array(per)
    return per.mean() if reduction == "mean" else per


def ragged(rng: np.random.Generator, T: int, lo: int, hi: int) -> list[torch.Tensor]:
    return [torch.from_numpy(rng.normal(scale=0.5, size=(int(rng.integers(lo, hi)), 3))) for _ in range(T)]


def pad(frames: list[torch.Tensor], fill: float = 0.0) -> tuple[torch.Tensor, list[int]]:
    n = max(f.shape[0] for f in frames)
    out = torch.full((len(frames), n, 3), fill, dtype=frames[0].dtype)
    for t, f in enumerate(frames):
        out[t, : f.shape[0]] = f
    return out, [f.shape[0] for f in frames]


# ---------------------------------------------------------------------------- values


def test_double_loop_reference_agrees_with_matrix_reference():
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(7, 3)), rng.normal(size=(5, 3))
    dp = [min(math.dist(a, b) for b in q) for a in p]
    dq = [min(math.dist(b, a) for a in p) for b in q]
    expect = 0.5 * (sum(dp) / len(dp) + sum(dq) / len(dq))
    got = chamfer_distance([torch.from_numpy(p)], torch.from_numpy(q)[None])
    assert abs(got.item() - expect) < 1e-12
    assert abs(naive_chamfer([p], [q]) - expect) < 1e-12


@pytest.mark.parametrize("directions", DIRECTIONS)
def test_ragged_kdtree_dense_naive_agree(directions):
    rng = np.random.default_rng(1)
    P = ragged(rng, 5, 3, 60)
    Q = ragged(rng, 5, 2, 80)
    expect = naive_chamfer(P, Q, directions, reduction="none")
    Qp, lq = pad(Q, fill=float("nan"))  # padding content must never matter
    Pp, lp = pad(P, fill=1e6)
    for method in ("kdtree", "dense"):
        for pts, plen in ((P, None), (Pp, lp)):
            got = chamfer_distance(
                pts,
                Qp,
                lengths=plen,
                surface_lengths=lq,
                method=method,
                directions=directions,
                reduction="none",
            )
            assert got.shape == (5,) and got.dtype == torch.float64
            np.testing.assert_allclose(got.numpy(), expect, rtol=0, atol=1e-9)
        got = chamfer_distance(P, Q, method=method, directions=directions)  # lists both sides
        assert got.ndim == 0
        assert abs(got.item() - expect.mean()) < 1e-9
    dense_1 = chamfer_distance(
        P, Qp, surface_lengths=lq, method="dense", dense_chunk_frames=1, directions=directions, reduction="none"
    )
    np.testing.assert_allclose(dense_1.numpy(), expect, rtol=0, atol=1e-9)


@pytest.mark.parametrize("workers", [2, 3, -1])
def test_kdtree_threads_agree_with_serial_and_naive(workers):
    """Frames split over threads give the serial values and gradients (ragged frames too)."""
    rng = np.random.default_rng(4)
    P = ragged(rng, 7, 3, 50)
    Q = [q.requires_grad_(True) for q in ragged(rng, 7, 2, 70)]
    expect = naive_chamfer(P, [q.detach() for q in Q], "both", reduction="none")
    serial = chamfer_distance(P, Q, method="kdtree", reduction="none")
    (gs,) = torch.autograd.grad(serial.sum(), Q[3])
    got = chamfer_distance(P, Q, method="kdtree", reduction="none", workers=workers)
    (gt,) = torch.autograd.grad(got.sum(), Q[3])
    np.testing.assert_allclose(got.detach().numpy(), expect, rtol=0, atol=1e-9)
    torch.testing.assert_close(gt, gs, rtol=0, atol=0)


@pytest.mark.parametrize("method", ["kdtree", "dense"])
def test_points_weight_mixes_the_two_directions(method):
    rng = np.random.default_rng(5)
    P, Q = ragged(rng, 4, 3, 40), ragged(rng, 4, 2, 60)
    a, b = (
        chamfer_distance(P, Q, method=method, directions=d, reduction="none")
        for d in ("points_to_surface", "surface_to_points")
    )
    assert not torch.allclose(a, b)  # so that a wrong weighting shows
    for w in (0.5, 0.85, 0.1):
        got = chamfer_distance(P, Q, method=method, reduction="none", points_weight=w)
        torch.testing.assert_close(got, w * a + (1 - w) * b, rtol=1e-12, atol=0)
    torch.testing.assert_close(chamfer_distance(P, Q, method=method, reduction="none"), 0.5 * (a + b), rtol=0, atol=0)


@pytest.mark.parametrize("w", [0.0, 1.0, -0.5, 2.0])
def test_bad_points_weight_refused(w):
    p = torch.zeros(1, 4, 3)
    with pytest.raises(PrimocapError, match="points_weight"):
        chamfer_distance(p, p, points_weight=w)


@pytest.mark.parametrize("workers", [0, -2, 1.5, True])
def test_bad_workers_refused(workers):
    p = torch.zeros(1, 4, 3)
    with pytest.raises(PrimocapError, match="workers"):
        chamfer_distance(p, p, workers=workers)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    T=st.integers(1, 3),
    directions=st.sampled_from(DIRECTIONS),
)
def test_property_methods_agree(seed, T, directions):
    rng = np.random.default_rng(seed)
    P, Q = ragged(rng, T, 1, 30), ragged(rng, T, 1, 30)
    expect = naive_chamfer(P, Q, directions, reduction="none")
    for method in ("kdtree", "dense"):
        got = chamfer_distance(P, Q, method=method, directions=directions, reduction="none")
        np.testing.assert_allclose(got.numpy(), expect, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "robust",
    [
        dict(kind="trim", keep=0.9),
        dict(kind="trim", keep=0.5),
        dict(kind="trim", keep=1.0),
        dict(kind="huber", delta=0.02),
        dict(kind="huber", delta=0.5),
    ],
)
@pytest.mark.parametrize("directions", DIRECTIONS)
def test_robust_variants_match_naive(robust, directions):
    rng = np.random.default_rng(2)
    P = ragged(rng, 4, 1, 50)
    Q = ragged(rng, 4, 1, 50)
    # a few gross outliers in the clouds
    P[0][0] += 10.0
    P[2][-1] -= 5.0
    expect = naive_chamfer(P, Q, directions, robust=robust, reduction="none")
    Qp, lq = pad(Q)
    for method in ("kdtree", "dense"):
        got = chamfer_distance(
            P, Qp, surface_lengths=lq, method=method, directions=directions, robust=robust, reduction="none"
        )
        np.testing.assert_allclose(got.numpy(), expect, rtol=0, atol=1e-9)


def test_trim_discards_outliers():
    rng = np.random.default_rng(3)
    Q = torch.from_numpy(rng.normal(size=(1, 200, 3)))
    P = Q.clone()
    P[0, :10] += 100.0  # 5% outliers
    plain = chamfer_distance(P, Q, directions="points_to_surface").item()
    trimmed = chamfer_distance(P, Q, directions="points_to_surface", robust=dict(kind="trim", keep=0.95)).item()
    assert plain > 1.0 and trimmed == 0.0


def test_identical_sets_give_zero_and_finite_gradients():
    rng = np.random.default_rng(4)
    X = torch.from_numpy(rng.normal(size=(2, 20, 3)))
    for method in ("kdtree", "dense"):
        for robust in (None, dict(kind="trim", keep=0.8), dict(kind="huber", delta=0.02)):
            P = X.clone().requires_grad_(True)
            Q = X.clone().requires_grad_(True)
            cd = chamfer_distance(P, Q, method=method, robust=robust)
            assert cd.item() == 0.0
            cd.backward()
            assert torch.isfinite(P.grad).all() and torch.isfinite(Q.grad).all()
    # partially coincident: one shared point among distinct ones, float32 too
    Q32 = X.float().clone().requires_grad_(True)
    P32 = torch.cat([X[:, :1], X[:, :1] + 0.3], dim=1).float().requires_grad_(True)
    for method in ("kdtree", "dense"):
        cd = chamfer_distance(P32, Q32, method=method)
        g = torch.autograd.grad(cd, (P32, Q32))
        assert all(torch.isfinite(x).all() for x in g)


def test_float32_and_mixed_dtypes():
    rng = np.random.default_rng(5)
    P, Q = ragged(rng, 3, 5, 40), ragged(rng, 3, 5, 40)
    expect = naive_chamfer(P, Q)
    got32 = chamfer_distance([p.float() for p in P], [q.float() for q in Q])
    assert got32.dtype == torch.float32 and abs(got32.item() - expect) < 1e-5
    Qp, lq = pad(Q)
    mixed = chamfer_distance([p.float() for p in P], Qp, surface_lengths=lq, method="dense")
    assert mixed.dtype == torch.float64 and abs(mixed.item() - expect) < 1e-6  # float32 input rounding


def test_single_frame_and_numpy_inputs():
    rng = np.random.default_rng(6)
    p, q = rng.normal(size=(9, 3)), rng.normal(size=(4, 3))
    expect = naive_chamfer([p], [q])
    for method in ("kdtree", "dense"):
        assert abs(chamfer_distance(p[None], q[None], method=method).item() - expect) < 1e-12
        per = chamfer_distance([torch.from_numpy(p)], q[None], method=method, reduction="none")
        assert per.shape == (1,)
    assert abs(chamfer_mm(p[None], q[None]) - 1000 * expect) < 1e-9


def test_chamfer_mm():
    rng = np.random.default_rng(7)
    P, Q = ragged(rng, 3, 2, 20), ragged(rng, 3, 2, 20)
    per = naive_chamfer(P, Q, reduction="none")
    mm = chamfer_mm([p.clone().requires_grad_(True) for p in P], Q)  # no grad needed or kept
    assert isinstance(mm, float) and abs(mm - 1000 * per.mean()) < 1e-8
    arr = chamfer_mm(P, Q, per_frame=True, method="dense")
    assert isinstance(arr, np.ndarray) and arr.shape == (3,)
    np.testing.assert_allclose(arr, 1000 * per, atol=1e-8, rtol=0)
    trimmed = chamfer_mm(P, Q, robust=dict(kind="trim", keep=0.5))
    assert trimmed <= mm
    with pytest.raises(PrimocapError, match="huber"):
        chamfer_mm(P, Q, robust=dict(kind="huber", delta=0.02))


def test_auto_uses_kdtree_on_cpu(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("dense path used on CPU")

    from primocap.geometry import chamfer

    monkeypatch.setattr(chamfer, "_nn_dense", boom)
    X = torch.randn(2, 10, 3, dtype=torch.float64)
    chamfer_distance(X, X + 0.1)


@pytest.mark.parametrize("directions", DIRECTIONS)
def test_kept_pairs(directions):
    """Pairs found on the same inputs give the searched value exactly; kept while the inputs
    move, they give an upper bound (the distance on a stale pair is never below the nearest)
    and their gradient is that of the naive reference on those pairs."""
    rng = np.random.default_rng(3)
    P, Q = ragged(rng, 3, 5, 30), ragged(rng, 3, 8, 40)
    pairs = nearest_pairs(P, Q, directions=directions)
    assert (pairs[0] is None) == (directions == "surface_to_points")
    assert (pairs[1] is None) == (directions == "points_to_surface")
    for method in ("kdtree", "dense"):
        torch.testing.assert_close(
            chamfer_distance(P, Q, directions=directions, pairs=pairs, reduction="none"),
            chamfer_distance(P, Q, directions=directions, method=method, reduction="none"),
            rtol=0,
            atol=1e-12,
        )
    moved = [q + 0.05 * torch.from_numpy(rng.normal(size=q.shape)) for q in Q]
    kept = chamfer_distance(P, moved, directions=directions, pairs=pairs, reduction="none")
    fresh = chamfer_distance(P, moved, directions=directions, reduction="none")
    assert bool((kept >= fresh - 1e-12).all()) and bool((kept > fresh).any())
    # naive reference of the kept-pair value and its gradient
    Qg = [q.clone().requires_grad_(True) for q in moved]
    chamfer_distance(P, Qg, directions=directions, pairs=pairs).backward()
    Qr = [q.clone().requires_grad_(True) for q in moved]
    per = []
    for t, (p, q) in enumerate(zip(P, Qr)):
        terms = []
        if pairs[0] is not None:
            terms.append((p - q[pairs[0][t, : len(p)]]).norm(dim=-1).mean())
        if pairs[1] is not None:
            terms.append((q - p[pairs[1][t, : len(q)]]).norm(dim=-1).mean())
        per.append(sum(terms) / len(terms))
    torch.stack(per).mean().backward()
    for a, b in zip(Qg, Qr):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-10, atol=1e-12)


def test_kept_pairs_errors():
    P, Q = torch.randn(2, 6, 3, dtype=torch.float64), torch.randn(2, 9, 3, dtype=torch.float64)
    pairs = nearest_pairs(P, Q)
    with pytest.raises(PrimocapError, match="idx_pq must be a \\(2, 5\\) index tensor"):
        chamfer_distance(P[:, :5], Q, pairs=pairs)
    with pytest.raises(PrimocapError, match="outside"):
        chamfer_distance(P, Q[:, :4], pairs=(pairs[0], torch.zeros(2, 4, dtype=torch.long)))
    with pytest.raises(PrimocapError, match="idx_qp"):
        chamfer_distance(P, Q, pairs=nearest_pairs(P, Q, directions="points_to_surface"))
    with pytest.raises(PrimocapError, match="directions"):
        nearest_pairs(P, Q, directions="up")
    with pytest.raises(PrimocapError, match="points has 2 frames"):
        nearest_pairs(P, Q[:1])
    mixed = nearest_pairs(P.float(), Q, method="dense")  # promoted to one dtype, as chamfer_distance does
    assert all(torch.equal(a, b) for a, b in zip(mixed, nearest_pairs(P.float().double(), Q, method="dense")))
    with pytest.raises(PrimocapError, match="tuple"):
        chamfer_distance(P, Q, pairs=pairs[0])


def test_point_trees():
    """Trees built once on the points pair each sample with its nearest point, as the search,
    for ragged clouds and ragged samples, on one thread or several; bad inputs are refused."""
    rng = np.random.default_rng(4)
    P, Q = ragged(rng, 4, 5, 30), ragged(rng, 4, 8, 40)
    trees = PointTrees(P)
    for workers in (1, 2):
        got = trees.nearest(Q, workers=workers)
        want = nearest_pairs(P, Q, directions="surface_to_points")[1]
        for t, q in enumerate(Q):
            naive = torch.cdist(q, P[t]).argmin(1)
            assert torch.equal(got[t, : len(q)], naive) and torch.equal(want[t, : len(q)], naive)
    with pytest.raises(PrimocapError, match="surface has 3 frames but the trees hold 4"):
        trees.nearest(Q[:3])
    with pytest.raises(PrimocapError, match="frame 1: points has 0 points"):
        PointTrees(torch.zeros(2, 4, 3), lengths=[4, 0])
    with pytest.raises(PrimocapError, match="workers"):
        trees.nearest(Q, workers=0)


def test_point_trees_samples_far_from_their_points():
    """A sample far from its own frame's points (nearer another frame's) is still paired within
    its frame (a naive argmin per frame)."""
    rng = np.random.default_rng(9)
    P = [torch.as_tensor(rng.normal(size=(20, 3))) for _ in range(5)]
    far = [torch.as_tensor(rng.normal(size=(15, 3)) + np.array([40.0 * k, -25.0, 3.0])) for k in range(5)]
    got = PointTrees(P).nearest(far, workers=2)
    for t, q in enumerate(far):
        assert torch.equal(got[t], torch.cdist(q, P[t]).argmin(1))


# ---------------------------------------------------------------------------- gradients


def separated_inputs(seed: int, T: int = 2, N: int = 4, M: int = 5):
    """Tiny random sets whose nearest neighbours are unambiguous (gaps >> gradcheck eps)."""
    rng = np.random.default_rng(seed)
    while True:
        P = rng.uniform(-1, 1, size=(T, N, 3))
        Q = rng.uniform(-1, 1, size=(T, M, 3))
        ok = True
        for t in range(T):
            D = np.sqrt(((P[t][:, None] - Q[t][None]) ** 2).sum(-1))
            for mat in (D, D.T):
                s = np.sort(mat, axis=1)
                ok &= bool((s[:, 1] - s[:, 0]).min() > 1e-2)
            ok &= bool(D.min() > 1e-2)
            # distinct distances within each direction so trimming's sort is stable too
            for d in (D.min(1), D.min(0)):
                s = np.sort(d)
                ok &= bool(np.diff(s).min() > 1e-3) if len(s) > 1 else True
        if ok:
            return torch.from_numpy(P), torch.from_numpy(Q)


@pytest.mark.parametrize("method", ["kdtree", "dense"])
@pytest.mark.parametrize(
    "robust", [None, dict(kind="trim", keep=0.7), dict(kind="huber", delta=0.3)], ids=["plain", "trim", "huber"]
)
def test_gradcheck(method, robust):
    P, Q = separated_inputs(8)
    Pr = P.clone().requires_grad_(True)
    Qr = Q.clone().requires_grad_(True)
    kw = dict(method=method, robust=robust)
    assert torch.autograd.gradcheck(lambda p: chamfer_distance(p, Q, **kw), (Pr,))
    assert torch.autograd.gradcheck(lambda q: chamfer_distance(P, q, **kw), (Qr,))
    assert torch.autograd.gradcheck(
        lambda p, q: chamfer_distance(p, q, reduction="none", directions="surface_to_points", **kw), (Pr, Qr)
    )


def test_gradients_match_naive_autograd_ragged():
    rng = np.random.default_rng(9)
    P, Q = ragged(rng, 3, 2, 25), ragged(rng, 3, 2, 25)

    def naive_torch(Ps, Qs):
        per = []
        for p, q in zip(Ps, Qs):
            D = (p[:, None] - q[None]).pow(2).sum(-1).sqrt()
            per.append(0.5 * (D.min(1).values.mean() + D.min(0).values.mean()))
        return torch.stack(per).mean()

    Pn = [p.clone().requires_grad_(True) for p in P]
    Qn = [q.clone().requires_grad_(True) for q in Q]
    gn = torch.autograd.grad(naive_torch(Pn, Qn), Pn + Qn)
    for method in ("kdtree", "dense"):
        Pm = [p.clone().requires_grad_(True) for p in P]
        Qpad, lq = pad(Q)
        Qpad.requires_grad_(True)
        cd = chamfer_distance(Pm, Qpad, surface_lengths=lq, method=method)
        g = torch.autograd.grad(cd, Pm + [Qpad])
        for a, b in zip(g[:3], gn[:3]):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
        for t in range(3):
            torch.testing.assert_close(g[3][t, : lq[t]], gn[3 + t], rtol=0, atol=1e-12)
            assert (g[3][t, lq[t] :] == 0).all()


# ---------------------------------------------------------------------------- errors


def test_empty_frames_raise_with_frame_index():
    X = torch.randn(3, 5, 3)
    frames = [torch.randn(4, 3), torch.zeros(0, 3), torch.randn(2, 3)]
    with pytest.raises(PrimocapError, match="frame 1: points has 0 points"):
        chamfer_distance(frames, X)
    with pytest.raises(PrimocapError, match="frame 2: surface has 0 points"):
        chamfer_distance(X, X, surface_lengths=[5, 5, 0])
    with pytest.raises(PrimocapError, match="frame 0: points"):
        chamfer_distance(X, X, lengths=[0, 5, 5], method="dense")
    with pytest.raises(PrimocapError, match="frame 0"):
        chamfer_distance(torch.zeros(1, 0, 3), torch.randn(1, 3, 3))


def test_bad_inputs_raise():
    X = torch.randn(3, 5, 3)
    with pytest.raises(PrimocapError, match="3 frames.*2"):
        chamfer_distance(X, X[:2])
    with pytest.raises(PrimocapError, match=r"\(T, N, 3\)"):
        chamfer_distance(X[0], X)
    with pytest.raises(PrimocapError, match="outside"):
        chamfer_distance(X, X, lengths=[5, 6, 1])
    with pytest.raises(PrimocapError, match="2 entries"):
        chamfer_distance(X, X, lengths=[5, 5])
    with pytest.raises(PrimocapError, match="non-finite"):
        bad = X.clone()
        bad[1, 2, 0] = float("nan")
        chamfer_distance(bad, X)
    with pytest.raises(PrimocapError, match="method"):
        chamfer_distance(X, X, method="fast")
    with pytest.raises(PrimocapError, match="keep"):
        chamfer_distance(X, X, robust=dict(kind="trim", keep=0.0))
    with pytest.raises(PrimocapError, match="unknown keys"):
        chamfer_distance(X, X, robust=dict(kind="huber", delta=0.1, keep=0.5))
    with pytest.raises(PrimocapError, match="lengths"):
        chamfer_distance(list(X), X, lengths=[5, 5, 5])


# ---------------------------------------------------------------------------- kd-tree helper


def test_nearest_neighbors_kdtree():
    rng = np.random.default_rng(10)
    src, dst = rng.normal(size=(50, 3)), rng.normal(size=(30, 3))
    D = np.sqrt(((src[:, None] - dst[None]) ** 2).sum(-1))
    idx, dist = nearest_neighbors_kdtree(src, dst)
    assert isinstance(idx, np.ndarray) and idx.dtype == np.int64
    np.testing.assert_array_equal(idx, D.argmin(1))
    np.testing.assert_allclose(dist, D.min(1), atol=1e-12, rtol=0)
    ti, td = nearest_neighbors_kdtree(torch.from_numpy(src).float().requires_grad_(True), torch.from_numpy(dst))
    assert ti.dtype == torch.long and td.dtype == torch.float32 and not td.requires_grad
    np.testing.assert_array_equal(ti.numpy(), D.argmin(1))
    i0, d0 = nearest_neighbors_kdtree(np.zeros((0, 3)), dst)
    assert i0.shape == (0,) and d0.shape == (0,)
    with pytest.raises(PrimocapError, match="0 points"):
        nearest_neighbors_kdtree(src, np.zeros((0, 3)))
    with pytest.raises(PrimocapError, match=r"\(N, 3\)"):
        nearest_neighbors_kdtree(src[:, :2], dst)


# ---------------------------------------------------------------------------- vertex error, MPJPE


def test_vertex_error_and_mpjpe():
    rng = np.random.default_rng(11)
    pred, gt = rng.normal(size=(4, 10, 3)), rng.normal(size=(4, 10, 3))
    d = np.linalg.norm(pred - gt, axis=-1)
    assert abs(vertex_error(pred, gt).item() - d.mean()) < 1e-12
    np.testing.assert_allclose(vertex_error(pred, gt, reduction="none").numpy(), d.mean(1), atol=1e-12)
    assert abs(vertex_error_mm(pred, gt) - 1000 * d.mean()) < 1e-9
    np.testing.assert_allclose(vertex_error_mm(pred, gt, per_frame=True), 1000 * d.mean(1), atol=1e-9)
    assert abs(mpjpe(pred, gt).item() - d.mean()) < 1e-12
    sel = [0, 3, 7]
    assert abs(mpjpe(pred, gt, joints=sel).item() - d[:, sel].mean()) < 1e-12
    mask = np.zeros(10, bool)
    mask[sel] = True
    assert abs(mpjpe_mm(pred, gt, joints=torch.from_numpy(mask)) - 1000 * d[:, sel].mean()) < 1e-9
    assert mpjpe_mm(pred, gt, per_frame=True).shape == (4,)
    # zero error: exact 0 with finite gradient
    x = torch.from_numpy(pred).requires_grad_(True)
    e = vertex_error(x, torch.from_numpy(pred))
    e.backward()
    assert e.item() == 0.0 and torch.isfinite(x.grad).all()


def test_vertex_error_mpjpe_shape_errors():
    a = torch.zeros(2, 5, 3)
    with pytest.raises(PrimocapError, match=r"\(2, 5, 3\).*\(2, 4, 3\)"):
        vertex_error(a, torch.zeros(2, 4, 3))
    with pytest.raises(PrimocapError, match=r"\(T, J, 3\)"):
        mpjpe(a[..., :2], a[..., :2])
    with pytest.raises(PrimocapError, match="joint indices"):
        mpjpe(a, a, joints=[0, 5])
    with pytest.raises(PrimocapError, match="mask"):
        mpjpe(a, a, joints=torch.ones(4, dtype=torch.bool))


def test_area_vertex_error_against_naive_loops():
    from primocap.evaluate.metrics import area_vertex_error, area_vertex_error_mm, vertex_areas

    g = torch.Generator().manual_seed(3)
    V, T = 7, 3
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [3, 4, 5], [1, 5, 6], [2, 4, 6]])
    gt = torch.randn(T, V, 3, generator=g, dtype=torch.float64)
    pred = gt + 0.1 * torch.randn(T, V, 3, generator=g, dtype=torch.float64)
    ref = []
    for t in range(T):
        w = np.zeros(V)
        for f in faces.tolist():
            a, b, c = (gt[t, k].numpy() for k in f)
            ar = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
            for k in f:
                w[k] += ar / 3
        e = np.linalg.norm((pred[t] - gt[t]).numpy(), axis=-1)
        ref.append((w * e).sum() / w.sum())
        np.testing.assert_allclose(vertex_areas(gt[t], faces).numpy(), w, atol=1e-12)
    np.testing.assert_allclose(area_vertex_error(pred, gt, faces, reduction="none").numpy(), ref, atol=1e-12)
    assert area_vertex_error_mm(pred, gt, faces) == pytest.approx(1000 * np.mean(ref))
    # an unused vertex (no face) carries no weight however wrong it is
    far = pred.clone()
    far[:, 0] += 100.0
    faces_no0 = faces[(faces != 0).all(1)]
    assert float(area_vertex_error(far, gt, faces_no0)) == pytest.approx(float(area_vertex_error(pred, gt, faces_no0)))
    assert torch.autograd.gradcheck(lambda p: area_vertex_error(p, gt, faces), (pred.clone().requires_grad_(True),))
    with pytest.raises(PrimocapError):
        area_vertex_error(pred, gt, faces, reduction="sum")


def test_posed_surface_in_chunks_is_the_body_in_one_call(anny_decimated):
    """``posed_surface`` over frames in chunks (of 3 here, the last one short) gives the body's
    vertices and joints in one call, in float32, from arrays as from tensors."""
    from primocap.body.metrics import posed_surface
    from primocap.geometry.rotations import axis_angle_to_rotmat

    torch.manual_seed(0)
    body = anny_decimated
    T = 7
    R = axis_angle_to_rotmat(0.3 * torch.randn(T, body.num_joints, 3))
    tr = torch.randn(T, 3) * 0.2
    sh = torch.rand(body.shape_dim) - 0.5
    with torch.no_grad():
        want = body(sh[None], R, tr)
    V, J = posed_surface(body, sh.numpy(), R.numpy(), tr.numpy(), chunk=3)
    assert V.dtype == torch.float32 and V.shape == want.vertices.shape and J.shape == want.joints.shape
    torch.testing.assert_close(V, want.vertices.float(), rtol=0, atol=1e-6)
    torch.testing.assert_close(J, want.joints.float(), rtol=0, atol=1e-6)

"""Capture from untracked clouds with a tiny prior and encoder, windowing, blending, validation."""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from primocap.capture.capture import (
    CaptureSettings,
    blend_weights,
    capture,
    output_timestamps,
    patch_span,
    patch_weights,
    plan_windows,
    poor_stretch,
    result_arrays,
)
from primocap.errors import PrimocapError
from primocap.io.pointclouds import PointCloudSequence, sequence_from_arrays
from primocap.model.config import Normalisation

SAMPLE = Path(__file__).resolve().parents[1] / "src" / "primocap" / "assets" / "samples" / "01_03.bvh"
"""The shipped sample clip (CMU skeleton): the tiny models train on it and the inputs come from it."""

RESULT_KEYS = {
    "timestamps",
    "mocap_framerate",
    "body_model",
    "joint_names",
    "shape",
    "rotations",
    "poses",
    "trans",
    "latents",
    "window_starts",
    "window_ends",
    "chamfer_mm_init",
    "chamfer_mm",
    "settings",
    "source",
    "licence",
    "frames_in",
    "seconds",
    "orientation_margin",
    "patches",
}


@pytest.fixture(scope="module")
def _dec():
    from primocap.body.anny import AnnyBody

    return AnnyBody("decimated")


@pytest.fixture(scope="module")
def _full():
    from primocap.body.anny import AnnyBody

    return AnnyBody("full")


@pytest.fixture(scope="module")
def models(tmp_path_factory, _dec):
    """(prior, encoder, normalisation, licence) from 2-step tiny trainings on the shipped sample clip."""
    from primocap.data.prepare import prepare_cache
    from primocap.model.checkpoint import load_prior
    from primocap.train.mapping import TrainMappingConfig, load_encoder, train_mapping
    from primocap.train.prior import TrainPriorConfig, train_prior

    root = tmp_path_factory.mktemp("capture-models")
    cache = prepare_cache([SAMPLE], root / "cache", workers=1)
    common = dict(steps=2, batch_size=2, log_every=1, ckpt_every=2, warmup_steps=2, bf16=False, threads=1)
    # absolute heights: these 2-step models are the ones the tests below were calibrated on (a prior
    # with height_ref is captured end to end in tests/test_other_body.py)
    tiny = dict(preset="tiny", frames=16, vertex_frames=8, height_ref=None)
    train_prior(TrainPriorConfig(data=cache, out=root / "prior", **tiny, **common))
    train_mapping(
        TrainMappingConfig(
            prior=root / "prior" / "last.safetensors",
            data=cache,
            out=root / "enc",
            max_frames=8,
            points_range=(16, 32),
            **common,
        )
    )
    prior, meta = load_prior(root / "prior" / "last.safetensors", _dec)
    enc, _ = load_encoder(root / "enc" / "last.safetensors", _dec)
    return prior, enc, Normalisation(**meta["normalisation"]), meta["licence"]


@pytest.fixture(scope="module")
def seq(_dec) -> PointCloudSequence:
    """2 s of the sample clip retargeted onto the decimated Anny, 200 points per frame at 10 fps."""
    from primocap.data.bvh import read_bvh
    from primocap.data.retarget import retarget_bvh
    from primocap.data.synth import SynthSettings, synthesize

    motion = retarget_bvh(read_bvh(SAMPLE), _dec)
    s, _gt = synthesize(motion, _dec, SynthSettings(points=200, fps=10.0, start=1.0, duration=2.0, seed=0))
    assert s.num_frames == 21 and (s.lengths == 200).all()
    return s


@pytest.fixture(scope="module")
def captured(models, seq, _dec, _full):
    prior, enc, norm, _ = models
    s = CaptureSettings(iters=3, refine_iters=2)
    t_out = output_timestamps(seq, 30.0, None)
    return capture(seq, prior, enc, norm, _dec, _full, s, t_out, progress=False), s


# -- capture ---------------------------------------------------------------------------------


def test_capture_result_arrays(captured, models, seq, _full):
    res, s = captured
    _, _, _, licence = models
    arrays = result_arrays(res, _full, s, "synthetic", licence, 30.0)
    assert set(arrays) == RESULT_KEYS
    T = 61  # 2 s at 30 fps, both ends included
    t = arrays["timestamps"]
    assert t.shape == (T,)
    np.testing.assert_allclose(t, seq.timestamps[0] + np.arange(T) / 30.0)
    assert t[0] == pytest.approx(seq.timestamps[0]) and t[-1] == pytest.approx(seq.timestamps[-1])
    J = _full.num_joints
    assert J == 31
    R = arrays["rotations"]
    assert R.shape == (T, J, 3, 3) and R.dtype == np.float32
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    assert arrays["poses"].shape == (T, 3 * J)
    assert arrays["trans"].shape == (T, 3)
    assert arrays["shape"].shape == (_full.shape_dim,)
    assert arrays["latents"].shape == (1, 4, 8)  # one window, tiny prior m=4, D=8
    assert arrays["window_starts"].shape == arrays["window_ends"].shape == (1,)
    assert float(arrays["mocap_framerate"]) == 30.0
    assert str(arrays["body_model"]) == _full.body_id
    assert list(arrays["joint_names"]) == _full.joint_names
    assert int(arrays["frames_in"]) == seq.num_frames
    assert json.loads(str(arrays["settings"]))["iters"] == 3
    for k in ("rotations", "poses", "trans", "shape"):
        assert np.isfinite(arrays[k]).all(), k
    # poses are the axis-angle of the rotations
    from primocap.geometry.rotations import axis_angle_to_rotmat

    back = axis_angle_to_rotmat(torch.as_tensor(arrays["poses"]).reshape(T, J, 3).double()).numpy()
    np.testing.assert_allclose(back, R, atol=1e-4)
    # the translation follows the subject (within 1.5 m of the clouds' centroids, for these 2-step models)
    cents = np.stack([p.mean(0) for p in seq.points])
    assert np.abs(arrays["trans"][::3, :2] - cents[:, :2]).max() < 1.5


def test_capture_chamfer_does_not_increase(captured):
    res, _ = captured
    assert np.isfinite(res.chamfer_mm_init) and np.isfinite(res.chamfer_mm)
    assert res.chamfer_mm_init > 0 and res.chamfer_mm > 0
    assert res.chamfer_mm <= res.chamfer_mm_init + 2.0  # mm; the estimate is noisy (random samples)
    assert len(res.history) == 1 and len(res.history[0]) == 5  # 3 latent + 2 refinement steps
    print(f"chamfer {res.chamfer_mm_init:.2f} -> {res.chamfer_mm:.2f} mm; history {res.history}")


def test_capture_iters_zero_is_encoder_only(models, seq, _dec, _full):
    prior, enc, norm, _ = models
    res = capture(
        seq,
        prior,
        enc,
        norm,
        _dec,
        _full,
        CaptureSettings(iters=0, refine_iters=0, surface_samples=300),
        np.array([seq.timestamps[0]]),
        progress=False,
    )
    assert res.chamfer_mm == res.chamfer_mm_init
    assert res.rotations.shape == (1, 31, 3, 3)
    assert res.history == [[]]


def test_capture_negative_iters_refused(models, seq, _dec, _full):
    prior, enc, norm, _ = models
    with pytest.raises(PrimocapError, match="iters"):
        capture(
            seq,
            prior,
            enc,
            norm,
            _dec,
            _full,
            CaptureSettings(iters=-1),
            output_timestamps(seq, 30.0, None),
            progress=False,
        )
    with pytest.raises(PrimocapError, match="refine-iters"):
        capture(
            seq,
            prior,
            enc,
            norm,
            _dec,
            _full,
            CaptureSettings(refine_iters=-1),
            output_timestamps(seq, 30.0, None),
            progress=False,
        )


@pytest.mark.parametrize("w", [0.0, 1.0, -0.2, 1.5])
def test_capture_points_weight_out_of_range_refused(models, seq, _dec, _full, w):
    prior, enc, norm, _ = models
    with pytest.raises(PrimocapError, match="points_weight"):
        capture(
            seq,
            prior,
            enc,
            norm,
            _dec,
            _full,
            CaptureSettings(points_weight=w),
            output_timestamps(seq, 30.0, None),
            progress=False,
        )


def test_window_loss_weights_the_two_chamfer_directions(models, seq, _dec):
    """points_weight w fits w * (points -> body) + (1 - w) * (body -> points); 0.5 is eq. 6."""
    from primocap.capture.capture import WindowFit
    from primocap.evaluate.metrics import chamfer_distance

    prior, enc, norm, _ = models
    idx = np.arange(seq.num_frames)

    def fit_and_loss(w):
        f = WindowFit(
            prior,
            enc,
            _dec,
            norm,
            seq,
            idx,
            float(seq.timestamps[0]),
            float(seq.timestamps[-1]),
            CaptureSettings(points_weight=w, surface_samples=300),
        )
        cd, _, _ = f.loss(torch.Generator().manual_seed(3))
        with torch.no_grad():
            S = f.surface(_dec, f.t_in, torch.Generator().manual_seed(3), 300)
        one_way = [
            float(chamfer_distance(f.fit_pad, S, lengths=f.fit_len, directions=d))
            for d in ("points_to_surface", "surface_to_points")
        ]
        return float(cd), one_way

    for w in (0.5, 0.8, 0.2):
        cd, (a, b) = fit_and_loss(w)
        assert a != pytest.approx(b, rel=1e-3)  # the two directions differ, so the test can tell w apart
        assert cd == pytest.approx(w * a + (1 - w) * b, rel=1e-5)


def _window(models, seq, body, **kw):
    from primocap.capture.capture import WindowFit

    prior, enc, norm, _ = models
    t = seq.timestamps
    return WindowFit(
        prior, enc, body, norm, seq, np.arange(seq.num_frames), float(t[0]), float(t[-1]), CaptureSettings(**kw)
    )


def test_read_drift_is_the_slope_of_the_points_median_path(models, seq, _dec):
    """The drift read is the least-squares slope (per unit of window time) of the points' median
    minus the body's, horizontal only: points moved by v (t - t_mid) raise it by v exactly."""
    f = _window(models, seq, _dec, surface_samples=300)
    f.start(0)
    f.read_drift()
    before = f.offset[1].detach().clone()
    assert before[2] == 0
    v = torch.tensor([0.4, -0.25, 0.3])
    with torch.no_grad():
        for i, m in enumerate(f.fit_len):
            f.fit_pad[i, :m] += v * (f.t_in[i] - f.t_mid)
        f.read_drift()
    torch.testing.assert_close(f.offset[1] - before, torch.tensor([0.4, -0.25, 0.0]), atol=1e-4, rtol=0)
    # the drift tilts the decoded path about the window's mid time, and nothing else
    R0, T0 = f.decode(f.t_in)
    with torch.no_grad():
        f.offset[1].zero_()
    R1, T1 = f.decode(f.t_in)
    torch.testing.assert_close(R0, R1)
    torch.testing.assert_close(T0 - T1, (f.t_in - f.t_mid)[:, None] * (before + torch.tensor([0.4, -0.25, 0.0])))


def test_read_height_moves_the_body_by_the_points_median_height(models, seq, _dec):
    """Naive reference: points raised by h (here 0.4 m, a person on a platform) raise the
    offset's height by h exactly, and only its height; the body decoded is moved, not posed."""
    f = _window(models, seq, _dec, surface_samples=300)
    f.start(0)
    f.read_height()
    before = f.offset.detach().clone()
    with torch.no_grad():
        for i, m in enumerate(f.fit_len):
            f.fit_pad[i, :m, 2] += 0.4
        R0, T0 = f.decode(f.t_in)
        f.read_height()
        R1, T1 = f.decode(f.t_in)
    torch.testing.assert_close(f.offset - before, torch.tensor([[0.0, 0.0, 0.4], [0.0, 0.0, 0.0]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(R0, R1)
    torch.testing.assert_close(T1 - T0, torch.tensor([0.0, 0.0, 0.4]).expand_as(T0), atol=1e-4, rtol=0)
    # a second reading of the same points moves it no further
    with torch.no_grad():
        f.read_height()
    torch.testing.assert_close(f.offset - before, torch.tensor([[0.0, 0.0, 0.4], [0.0, 0.0, 0.0]]), atol=1e-4, rtol=0)


def test_encoder_alone_reads_the_height_of_a_person_on_a_platform(models, _dec):
    """A person standing on a 0.5 m platform (the points raised by 0.5 m): the encoder alone
    places the root near its usual height; with the height read (the default) it is within
    5 cm of the truth, and without it further than that."""
    from dataclasses import replace as dc_replace

    from primocap.data.synth import SynthSettings, synthesize

    prior, enc, norm, _ = models
    m = _static_motion(_dec, 0.0, T=21)
    m = dc_replace(m, trans=m.trans + np.array([0.0, 0.0, 0.5], dtype=np.float32))
    seq, gt = synthesize(m, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=2.0, seed=0))
    s = CaptureSettings(iters=0, refine_iters=0)
    err = {}
    for read in (False, True):
        res = capture(seq, prior, enc, norm, _dec, _dec, replace(s, read_height=read), gt["timestamps"], progress=False)
        err[read] = float(np.abs(res.trans[:, 2] - gt["trans"][:, 2]).mean())
    assert err[True] < 0.05 < err[False], err


@pytest.mark.parametrize("u", [0.15, 0.85])
def test_shape_read_finds_the_height_of_a_short_and_a_tall_person(_dec, u):
    """Clouds of the prior's decoded body at about 1.29 m (u = 0.15 of Anny's height range) and
    1.98 m (0.85), the fit starting from the mean body (1.64 m): the shape read's body is within
    5 cm of their height, its feet within 5 cm of the lowest points. (This untrained prior poses
    the body a little differently for each shape, so the Chamfer's minimum is shallow.)"""
    truth = _dec.height_shape(u)
    s = CaptureSettings(surface_samples=2000, probe_points=None, shape_candidates=9)
    _, f, _ = _window_of_posed_clouds(_dec, {}, s, shape=truth)
    f.start(0)
    f.read_height()
    with torch.no_grad():
        f.read_shape(9)
        foot = f.body(f.beta[None], *f.decode(f.t_in)).vertices[..., 2].amin(-1)
    tall = float(_dec.height(truth[None])[0])
    lowest = torch.stack([f.fit_pad[i, :m, 2].min() for i, m in enumerate(f.fit_len)])
    assert abs(float(_dec.height(f.beta.detach()[None])[0]) - tall) < 0.05
    assert float((foot - lowest).abs().mean()) < 0.05


def test_shape_read_needs_a_height_control_and_a_free_shape(models, seq, _dec):
    """The shape read leaves the shape alone on a patch's window (its shape is the window's) and
    on a body without a height control; otherwise it sets the height phenotype only."""
    from primocap.body.synthetic import make_tiny_body

    f = _window(models, seq, _dec, surface_samples=300)
    f.start(0)
    assert f.read_shape(9) is not None
    moved = f.beta.detach() != 0
    assert moved.tolist() == [lab == "height" for lab in ("gender", "age", "muscle", "weight", "height", "proportions")]
    f.beta.data.zero_()
    f.is_patch = True  # a patch's window
    assert f.read_shape(9) is None and not f.beta.detach().any()
    assert make_tiny_body().height_shape(0.5) is None
    with pytest.raises(PrimocapError, match="shape-candidates"):
        capture(seq, *models[:3], _dec, _dec, CaptureSettings(shape_candidates=2), seq.timestamps, progress=False)


def test_encoder_alone_follows_a_walk_the_prior_decodes_slower(models, _dec):
    """A body gliding 1.2 m sideways in 2 s: the encoder's reading decoded by a 2-step prior stays
    about in place; with the drift read (the default) the captured root's path about its mean
    follows the body's (where it is on average is the encoder's centre reading, not the drift)."""
    from dataclasses import replace as dc_replace

    from primocap.data.synth import SynthSettings, synthesize

    prior, enc, norm, _ = models
    m = _static_motion(_dec, 0.0, T=21)
    m = dc_replace(m, trans=m.trans + np.outer(np.linspace(0, 1.2, 21), [1.0, 0.0, 0.0]).astype(np.float32))
    seq, gt = synthesize(m, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=2.0, seed=0))
    s = CaptureSettings(iters=0, refine_iters=0)
    err = {}
    for drift in (False, True):
        res = capture(seq, prior, enc, norm, _dec, _dec, replace(s, read_drift=drift), gt["timestamps"], progress=False)
        path = (res.trans - res.trans.mean(0)) - (gt["trans"] - gt["trans"].mean(0))
        err[drift] = float(np.linalg.norm(path[:, :2], axis=1).mean())
    assert err[True] < 0.5 * err[False] and err[True] < 0.1, err


def test_reverse_samples_fit_the_body_to_points_direction_on_a_subset(models, seq, _dec):
    """reverse_samples k: the body-to-points mean runs over the first k samples only; all
    of them (None, or more than there are) is the plain weighted Chamfer."""
    from primocap.evaluate.metrics import chamfer_distance

    for k in (None, 300, 40, 5000):
        f = _window(models, seq, _dec, surface_samples=300, reverse_samples=k)
        cd, _, _ = f.loss(torch.Generator().manual_seed(3))
        with torch.no_grad():
            S = f.surface(_dec, f.t_in, torch.Generator().manual_seed(3), 300)
        kw = {"lengths": f.fit_len}
        a = float(chamfer_distance(f.fit_pad, S, directions="points_to_surface", **kw))
        b = float(chamfer_distance(f.fit_pad, S[:, : k or 300], directions="surface_to_points", **kw))
        assert float(cd) == pytest.approx(0.85 * a + 0.15 * b, rel=1e-5)


def test_match_every_keeps_the_samples_and_pairs_between_searches(models, seq, _dec, monkeypatch):
    """match_every k: one neighbour search per k optimiser steps, the same surface samples in
    between; the kept pairs give an upper bound of the Chamfer on the moved body."""
    import primocap.capture.capture as cap

    calls = []
    real, real_trees = cap.nearest_pairs, cap.PointTrees.nearest
    monkeypatch.setattr(cap, "nearest_pairs", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(cap.PointTrees, "nearest", lambda *a, **k: calls.append(1) or real_trees(*a, **k))
    for k, searches in ((1, 7), (3, 3), (7, 1)):
        calls.clear()
        f = _window(models, seq, _dec, surface_samples=200, match_every=k)
        opt = torch.optim.Adam([f.z], lr=0.05)
        f._run(opt, 7, torch.Generator().manual_seed(0), None)
        assert len(calls) == 2 * searches  # one search per direction
    f = _window(models, seq, _dec, surface_samples=200)
    cd0, _, match = f.loss(torch.Generator().manual_seed(1))
    with torch.no_grad():
        f.z.add_(0.3 * torch.randn_like(f.z))
    kept, _, again = f.loss(None, match)
    assert again is match
    fresh = f._chamfer(
        cap.interpolate_barycentric(f.body(f.beta[None], *f.decode(f.t_in)).vertices, _dec.faces(), *match[0]), "mean"
    )
    assert float(kept) >= float(fresh) - 1e-9 and float(kept) != float(cd0)


def test_last_stage_rates_fall_along_a_cosine_and_are_restored(models, seq, _dec, monkeypatch):
    """``_run(decay=d)``: step i runs at lr * (d + (1 - d) (1 + cos(pi i / (n - 1))) / 2), from
    lr to d * lr; the groups (shared with later optimisers) get their rates back. The stages give
    the decay to the refinement's steps, or to the latent fit's without a refinement; the
    averaging of ``average_last`` to the refinement's only."""
    import primocap.capture.capture as cap

    f = _window(models, seq, _dec, surface_samples=100)
    opt = torch.optim.Adam([{"params": [f.z], "lr": 0.05}, {"params": [f.beta], "lr": 0.02}])
    seen, real = [], cap.WindowFit.loss
    monkeypatch.setattr(
        cap.WindowFit, "loss", lambda self, *a: seen.append([g["lr"] for g in opt.param_groups]) or real(self, *a)
    )
    f._run(opt, 5, torch.Generator().manual_seed(0), None, decay=0.1)
    want = [0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * i / 4)) for i in range(5)]
    np.testing.assert_allclose(np.array(seen), np.outer(want, [0.05, 0.02]), rtol=1e-12)
    assert [g["lr"] for g in opt.param_groups] == [0.05, 0.02]
    seen.clear()
    f._run(opt, 3, torch.Generator().manual_seed(0), None)  # the default: constant rates
    assert seen == [[0.05, 0.02]] * 3
    decays = []
    monkeypatch.setattr(
        cap.WindowFit,
        "_run",
        lambda self, opt, n, gen, bar, decay=1.0, average=0.0, span=None: (
            decays.append((n, decay, average, span)) or [1.0] * n
        ),
    )
    for refine, want in ((0, [(8, 0.2, 0.0, None)]), (5, [(8, 1.0, 0.0, None)])):
        decays.clear()
        s = replace(
            f.s,
            iters=8,
            refine_iters=refine,
            unfold=False,
            swap_limbs=(),
            lr_final=0.2,
            average_last=0.4,
            fine_last=1.0,
        )
        g = _window(models, seq, _dec, surface_samples=100)
        g.s = s
        st = cap.FitState(gen=torch.Generator().manual_seed(0), groups=[{"params": [g.z], "lr": 0.03}])
        st.opt = torch.optim.Adam(st.groups)
        st = cap.fit_latent(g, st, None)
        assert decays == want
        if refine:  # the refinement's run in two parts (before and after the front/back confirmation)
            cap.settle(g, cap.refine(g, st, None), None)
            assert decays[-2:] == [(3, 0.2, 0.4, (0, 5)), (2, 0.2, 0.4, (3, 5))]


def test_a_run_in_two_parts_is_the_run_in_one(models, seq, _dec):
    """``_run`` in two parts (``span``) takes the same steps as in one, bit for bit: the same
    cosine of rates, the same averaged steps (only the part that ends the schedule averages)."""
    ends = []
    for parts in ((10,), (4, 6), (6, 4)):  # the averaged steps (the last 4) in the last part
        f = _window(models, seq, _dec, surface_samples=100)
        opt = torch.optim.Adam([{"params": [f.z], "lr": 0.05}, {"params": [f.beta], "lr": 0.02}])
        gen, off = torch.Generator().manual_seed(0), 0
        for n in parts:
            f._run(opt, n, gen, None, decay=0.3, average=0.4, span=(off, 10))
            off += n
        ends.append((f.z.detach().clone(), f.beta.detach().clone()))
    for z, beta in ends[1:]:
        assert torch.equal(z, ends[0][0]) and torch.equal(beta, ends[0][1])


def test_last_steps_average_ends_at_the_mean_of_their_iterates(models, seq, _dec, monkeypatch):
    """``_run(average=a)`` ends with every variable at the mean of its values after each of the
    last ceil(a n) steps (a naive mean of the recorded iterates); a = 0 leaves the last step's."""
    f = _window(models, seq, _dec, surface_samples=100)
    opt = torch.optim.Adam([{"params": [f.z], "lr": 0.05}, {"params": [f.beta], "lr": 0.02}])
    seen, step = [], opt.step

    def record(*a, **k):
        out = step(*a, **k)
        seen.append((f.z.detach().clone(), f.beta.detach().clone()))
        return out

    monkeypatch.setattr(opt, "step", record)
    f._run(opt, 10, torch.Generator().manual_seed(0), None, average=0.4)
    want = [torch.stack([s[v] for s in seen[-4:]]).mean(0) for v in (0, 1)]
    torch.testing.assert_close(f.z.detach(), want[0], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(f.beta.detach(), want[1], rtol=1e-6, atol=1e-7)
    assert not torch.equal(f.z.detach(), seen[-1][0])  # the mean, not the last iterate
    seen.clear()
    f._run(opt, 3, torch.Generator().manual_seed(0), None)
    assert torch.equal(f.z.detach(), seen[-1][0])


def test_fine_last_fits_only_the_last_steps_on_every_point(models, seq, _dec, monkeypatch):
    """With ``fine_last`` f < 1 the steps before the last ceil(f n) of the last stage (never fewer
    than its averaged steps) fit the probes' subset, the latent fit before a refinement too; the
    schedule (``span``) is the whole stage's either way; f = 1 fits every step on all points."""
    import primocap.capture.capture as cap

    seen, real = [], cap.WindowFit._run
    monkeypatch.setattr(
        cap.WindowFit,
        "_run",
        lambda self, opt, n, gen, bar, decay=1.0, average=0.0, span=None: (
            seen.append((self.samples, n, span)) or real(self, opt, n, gen, bar, decay, average, span)
        ),
    )
    base = {"surface_samples": 100, "fit_points": 200, "probe_points": 50, "unfold": False, "swap_limbs": ()}
    cases = [
        (
            {"iters": 8, "refine_iters": 10, "average_last": 0.2, "fine_last": 0.5},
            [(25, 8, None), (25, 5, (0, 10)), (100, 3, (5, 10)), (100, 2, (8, 10))],
        ),
        (
            {"iters": 8, "refine_iters": 10, "average_last": 0.2, "fine_last": 1.0},
            [(100, 8, None), (100, 8, (0, 10)), (100, 2, (8, 10))],
        ),
        (
            {"iters": 8, "refine_iters": 10, "average_last": 0.8, "fine_last": 0.1},
            [(25, 8, None), (25, 2, (0, 10)), (100, 8, (2, 10))],
        ),
        ({"iters": 8, "refine_iters": 0, "fine_last": 0.5}, [(25, 4, (0, 8)), (100, 4, (4, 8))]),
    ]
    for kw, want in cases:
        f = _window(models, seq, _dec, **base, **kw)
        st = cap.FitState(gen=torch.Generator().manual_seed(0), groups=[{"params": [f.z], "lr": 0.03}])
        st.opt = torch.optim.Adam(st.groups)
        seen.clear()
        cap.settle(f, cap.refine(f, cap.fit_latent(f, st, None), None), None)
        assert seen == want, kw
        assert f.samples == 100 and f.fit_pad.shape[1] == 200  # the fit's points are back


def test_coarse_uses_the_probe_subset_and_restores_the_fit(models, seq, _dec):
    f = _window(models, seq, _dec, surface_samples=300, fit_points=200, probe_points=50)
    full = (f.fit_pad.clone(), list(f.fit_len), f.samples)
    assert full[0].shape[1] == 200 and full[2] == 300
    with f.coarse():
        assert f.fit_pad.shape[1] == 50 and f.fit_len == [50] * seq.num_frames and f.samples == 75
        kept = {tuple(x) for x in f.fit_pad[0].tolist()}
        assert kept <= {tuple(x) for x in full[0][0].tolist()}  # a subset of the fitted points
        cd, _, match = f.loss(torch.Generator().manual_seed(0))
        assert match[0][0].shape == (seq.num_frames, 75)
    assert torch.equal(f.fit_pad, full[0]) and f.fit_len == full[1] and f.samples == 300
    same = _window(models, seq, _dec, surface_samples=300, fit_points=200)
    with same.coarse():  # without probe_points: the fit itself
        assert same.fit_pad.shape[1] == 200 and same.samples == 300
    f.release()  # the window's points go, the probe's subset with them
    assert f.fit_pad is None and f.probe is None and f.all_pts == []


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"probe_points": 0}, "probe-points"),
        ({"match_every": 0}, "match-every"),
        ({"fine_last": 0.0}, "fine-last"),
        ({"fine_last": 1.5}, "fine-last"),
        ({"reverse_samples": 0}, "reverse-samples"),
        ({"lr_final": 0.0}, "lr-final"),
        ({"lr_final": 1.5}, "lr-final"),
        ({"average_last": -0.1}, "average-last"),
        ({"average_last": 1.2}, "average-last"),
        ({"patch_ratio": 0.9}, "patch-ratio"),
        ({"patch_ratio": -1.0}, "patch-ratio"),
        ({"patch_min_s": 0.0}, "patch-min-s"),
        ({"patch_window_s": (1.0, -1.0)}, "patch-window-s"),
        ({"patch_window_s": ()}, "patch-window-s"),
        ({"patch_gain": 1.0}, "patch-gain"),
    ],
)
def test_matching_settings_refused(models, seq, _dec, _full, kw, msg):
    prior, enc, norm, _ = models
    with pytest.raises(PrimocapError, match=msg):
        capture(seq, prior, enc, norm, _dec, _full, CaptureSettings(**kw), seq.timestamps, progress=False)


def test_cli_commands_take_the_capture_settings():
    """capture, benchmark and demo embed CaptureSettings: its defaults, and its options parsed into it."""
    import tyro

    from primocap.cli import BenchmarkCmd, CaptureCmd, DemoCmd

    for cmd, args in ((CaptureCmd, ["in", "--out", "r.npz"]), (BenchmarkCmd, ["--out", "b"]), (DemoCmd, [])):
        assert tyro.cli(cmd, args=args).settings == CaptureSettings(), cmd.__name__
        got = tyro.cli(cmd, args=args + ["--iters", "7", "--no-unfold", "--robust", "trim", "--seed", "3"]).settings
        assert (got.iters, got.unfold, got.robust, got.seed) == (7, False, "trim", 3), cmd.__name__
        assert got.refine_iters == CaptureSettings.refine_iters


def test_capture_sparse_frames(models, seq, _dec, _full):
    """Frames with only ~20 points (different counts per frame) work."""
    prior, enc, norm, _ = models
    rng = np.random.default_rng(0)
    pts = [p[rng.choice(len(p), int(rng.integers(18, 23)), replace=False)] for p in seq.points]
    sparse = sequence_from_arrays(pts, seq.timestamps)
    res = capture(
        sparse,
        prior,
        enc,
        norm,
        _dec,
        _full,
        CaptureSettings(iters=1, refine_iters=1, surface_samples=300),
        output_timestamps(sparse, 30.0, None),
        progress=False,
    )
    assert np.isfinite(res.rotations).all() and np.isfinite(res.trans).all()
    assert np.isfinite(res.chamfer_mm) and np.isfinite(res.chamfer_mm_init)


def test_capture_several_windows(models, seq, _dec, _full):
    """Short windows force the cross-fade path: outputs stay finite rotations, one latent per window."""
    prior, enc, norm, _ = models
    s = CaptureSettings(iters=1, refine_iters=1, window_s=0.8, overlap_s=0.3, surface_samples=300, fit_points=100)
    t_out = output_timestamps(seq, 30.0, None)
    res = capture(seq, prior, enc, norm, _dec, _full, s, t_out, progress=False)
    W = len(plan_windows(seq.timestamps, 0.8, 0.3))
    assert W >= 3
    assert res.latents.shape[0] == W == len(res.window_starts)
    R = res.rotations
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    assert np.isfinite(res.trans).all()
    # cross-fading keeps the translation continuous (no jumps larger than a fast walk allows)
    assert np.abs(np.diff(res.trans, axis=0)).max() < 0.5


def test_capture_windows_side_by_side_as_one_after_another(models, seq, _dec, _full):
    """With two threads the windows (and a lone window's patches) are fitted side by side, each
    on one thread: the capture is the one-thread capture (no state shared), to rounding (the
    decoding after the fits, and a lone window's own fit, run on two threads)."""
    prior, enc, norm, _ = models
    t_out = output_timestamps(seq, 30.0, None)
    n = torch.get_num_threads()
    # several windows; one window and its patches
    for window_s, patch, tol in ((0.8, 1.3, 1e-6), (10.0, 1.01, 1e-4)):
        s = CaptureSettings(
            iters=2,
            refine_iters=2,
            flip_probe_iters=1,
            window_s=window_s,
            overlap_s=0.3,
            surface_samples=300,
            fit_points=100,
            patch_ratio=patch,
            patch_min_s=0.2,
            patch_window_s=(0.6, 0.9),
            patch_gain=0.0,
            heading_readings=2,  # fewer starts: a lone window's two-thread rounding stays under tol
        )
        runs = []
        try:
            for threads in (1, 2):
                torch.set_num_threads(threads)
                runs.append(capture(seq, prior, enc, norm, _dec, _full, s, t_out, progress=False))
        finally:
            torch.set_num_threads(n)
        a, b = runs
        assert len(a.window_starts) == len(b.window_starts) >= (3 if window_s < 1 else 1)
        np.testing.assert_allclose(a.rotations, b.rotations, atol=tol)
        np.testing.assert_allclose(a.trans, b.trans, atol=tol)
        np.testing.assert_allclose(a.patches, b.patches, atol=tol)
        assert len(a.patches) == (0 if window_s < 1 else 1) and a.chamfer_mm == pytest.approx(
            b.chamfer_mm, rel=100 * tol
        )


def test_capture_deterministic(models, seq, _dec, _full):
    prior, enc, norm, _ = models
    s = CaptureSettings(iters=1, refine_iters=1, surface_samples=300, fit_points=100)
    t = np.array([seq.timestamps[0], seq.timestamps[-1]])
    a = capture(seq, prior, enc, norm, _dec, _full, s, t, progress=False)
    b = capture(seq, prior, enc, norm, _dec, _full, s, t, progress=False)
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.trans, b.trans)


def test_capture_without_encoder_starts_at_prior_mean(models, seq, _dec, _full):
    """encoder=None (the single-code baseline's path) starts every window at z = 0."""
    prior, _, norm, _ = models
    s = CaptureSettings(iters=0, refine_iters=0, surface_samples=300, fit_points=100)
    res = capture(seq, prior, None, norm, _dec, _full, s, np.array([seq.timestamps[0]]), progress=False)
    assert np.all(res.latents == 0)
    res = capture(
        seq,
        prior,
        None,
        norm,
        _dec,
        _full,
        CaptureSettings(iters=2, refine_iters=0, surface_samples=300),
        np.array([seq.timestamps[0]]),
        progress=False,
    )
    assert np.abs(res.latents).max() > 0


def test_refinement_fits_what_the_prior_cannot(_dec, _full):
    """Clouds of a pose outside a (random, untrained) prior: the smooth residual stage brings the
    Chamfer far below the latent-only fit with the same number of iterations."""
    from primocap.data.motion import Motion
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    T = 11
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (T, _dec.num_joints, 3, 3)).copy()
    from primocap.geometry.rotations import axis_angle_to_rotmat

    arm = _dec.joint_names.index("LeftArm")
    for i in range(T):  # the left arm swings up over one second
        R[i, arm] = axis_angle_to_rotmat(torch.tensor([0.0, 0.0, 1.2 * i / (T - 1)])).numpy()
    motion = Motion(
        np.arange(T) / 10.0,
        R,
        np.tile([0.0, 0.0, 0.95], (T, 1)).astype(np.float32),
        np.zeros(_dec.shape_dim, np.float32),
        _dec.body_id,
        list(_dec.joint_names),
        source="test",
    )
    seq, gt = synthesize(motion, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=0))
    norm = Normalisation()
    # without the height read: this compares the refinement with the latent fit alone
    base = dict(surface_samples=600, fit_points=300, headings=1, read_height=False)
    paper = capture(
        seq,
        prior,
        None,
        norm,
        _dec,
        _dec,
        CaptureSettings(iters=80, refine_iters=0, **base),
        seq.timestamps,
        progress=False,
    )
    refined = capture(
        seq,
        prior,
        None,
        norm,
        _dec,
        _dec,
        CaptureSettings(iters=40, refine_iters=40, **base),
        seq.timestamps,
        progress=False,
    )
    print(f"latent-only {paper.chamfer_mm:.1f} mm, refined {refined.chamfer_mm:.1f} mm")
    assert refined.chamfer_mm < 0.7 * paper.chamfer_mm


def _static_motion(body, root_yaw: float, T: int = 11):
    from primocap.data.motion import Motion
    from primocap.geometry.rotations import axis_angle_to_rotmat

    R = np.broadcast_to(np.eye(3, dtype=np.float32), (T, body.num_joints, 3, 3)).copy()
    R[:, 0] = axis_angle_to_rotmat(torch.tensor([0.0, 0.0, root_yaw])).numpy()
    return Motion(
        np.arange(T) / 10.0,
        R,
        np.tile([0.3, -0.2, 0.95], (T, 1)).astype(np.float32),
        np.zeros(body.shape_dim, np.float32),
        body.body_id,
        list(body.joint_names),
        source="test",
    )


def _root_yaw_error_deg(res, gt) -> float:
    import roma

    d = roma.rotmat_geodesic_distance(
        torch.as_tensor(res.rotations[:, 0]).float(), torch.as_tensor(gt["rotations"][:, 0]).float()
    )
    return float(d.mean()) * 57.2958


def test_flip_probe_turns_a_body_seen_from_behind(_dec):
    """Clouds of the prior's own start (z = 0) turned half-way round about the root: without the
    probe (and with one heading) the fit stays turned away; the front/back probe turns it round."""
    from dataclasses import replace

    from primocap.data.synth import SynthSettings, synthesize
    from primocap.geometry.rotations import axis_angle_to_rotmat
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    motion = _static_motion(_dec, 0.0)
    seq0, _ = synthesize(motion, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=0))
    norm, none = Normalisation(), CaptureSettings(iters=0, refine_iters=0, headings=1, flip_probe_iters=0)
    start = capture(seq0, prior, None, norm, _dec, _dec, none, motion.timestamps, progress=False)
    R = start.rotations.copy()
    R[:, 0] = axis_angle_to_rotmat(torch.tensor([0.0, 0.0, np.pi])).numpy() @ R[:, 0]
    turned = replace(motion, rotations=R.astype(np.float32), trans=start.trans.astype(np.float32))
    seq, gt = synthesize(turned, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=1))
    base = dict(surface_samples=600, fit_points=300, headings=1, iters=30, refine_iters=0)
    kinds = {  # without the probe, with it, and with it on a subset of the points (samples in proportion)
        "plain": {"flip_probe_iters": 0},
        "probed": {"flip_probe_iters": 10},
        "cheap": {"flip_probe_iters": 10, "probe_points": 40},
    }
    fit = {
        k: capture(seq, prior, None, norm, _dec, _dec, CaptureSettings(**kw, **base), gt["timestamps"], progress=False)
        for k, kw in kinds.items()
    }
    plain, probed = fit["plain"], fit["probed"]
    print(
        f"root error without probe {_root_yaw_error_deg(plain, gt):.0f} deg, with {_root_yaw_error_deg(probed, gt):.0f} deg"
    )
    assert _root_yaw_error_deg(plain, gt) > 120
    assert _root_yaw_error_deg(probed, gt) < 30
    assert probed.chamfer_mm < 0.5 * plain.chamfer_mm
    assert _root_yaw_error_deg(fit["cheap"], gt) < 30
    with pytest.raises(PrimocapError, match="flip_probe_iters must be >= 0"):
        capture(
            seq, prior, None, norm, _dec, _dec, CaptureSettings(flip_probe_iters=-1), seq.timestamps, progress=False
        )


def _encoder_reading(prior, heading: float, centre_xy: tuple[float, float]):
    """A heading-reading point-cloud encoder whose frame outputs are fixed to ``heading`` and
    ``centre_xy`` (normalised units, in the turned frame): its frame head is zeroed, its bias set."""
    from primocap.model.pointnet import PointCloudEncoder, PointEncoderConfig, heading_targets

    enc = PointCloudEncoder(prior.cfg, PointEncoderConfig(widths=(16, 32), heading=True)).eval()
    with torch.no_grad():
        enc.frame_head.weight.zero_()
        enc.frame_head.bias.copy_(torch.cat([heading_targets(torch.tensor(heading)), torch.tensor(centre_xy)]))
    return enc


def test_capture_starts_from_the_encoders_heading_and_centre(_dec):
    """With iters 0, no front/back probe and no drift read, the result is the encoder's first reading decoded: the
    prior's motion turned by the predicted heading about the clouds' centre, moved by the predicted root centre."""
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.geometry.rotations import heading, rotation_z, sixd_to_rotmat
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    seq, gt = synthesize(
        _static_motion(_dec, 0.0), _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=0)
    )
    h0, c = 2.0, (0.05, -0.1)
    enc = _encoder_reading(prior, h0, c)
    norm = Normalisation()
    s = CaptureSettings(iters=0, refine_iters=0, headings=1, flip_probe_iters=0, read_drift=False, read_height=False)
    res = capture(seq, prior, enc, norm, _dec, _dec, s, seq.timestamps, progress=False)
    cents = np.stack([p.mean(0) for p in seq.points])
    centre = torch.tensor([cents[:, 0].mean(), cents[:, 1].mean(), 0.0], dtype=torch.float32)
    pts = (torch.as_tensor(np.stack(seq.points)) - centre)[None] / norm.trans_scale  # 300 points: all read
    t = torch.as_tensor(
        (seq.timestamps - seq.timestamps[0]) / (seq.timestamps[-1] - seq.timestamps[0]), dtype=torch.float32
    )
    with torch.no_grad():
        mu = enc.hypotheses(pts, torch.ones(pts.shape[:3], dtype=torch.bool), t[None])[1]
        dec = prior.decoder(mu[:, 0], torch.zeros(1, _dec.shape_dim), t[None])
    got = heading(torch.as_tensor(res.rotations[:, 0]))
    want = heading(rotation_z(torch.tensor(h0)) @ sixd_to_rotmat(dec.pose6d[0, :, 0]))
    torch.testing.assert_close(torch.cos(got - want), torch.ones_like(got), atol=1e-5, rtol=0)
    offset = rotation_z(torch.tensor(h0)) @ torch.tensor([c[0], c[1], 0.0]) * norm.trans_scale
    T = (dec.trans[0] * norm.trans_scale) @ rotation_z(torch.tensor(h0)).T + centre + offset
    torch.testing.assert_close(torch.as_tensor(res.trans), T, atol=1e-4, rtol=0)
    # with 4 headings, the turns tried are spaced from the reading: the kept one is h0 + k pi / 2
    res4 = capture(seq, prior, enc, norm, _dec, _dec, replace(s, headings=4), seq.timestamps, progress=False)
    turn = heading(torch.as_tensor(res4.rotations[:, 0])) - heading(sixd_to_rotmat(dec.pose6d[0, :, 0])) - h0
    torch.testing.assert_close(torch.cos(4 * turn), torch.ones_like(turn), atol=1e-4, rtol=0)


def test_flip_probe_tries_the_encoders_other_reading(_dec):
    """A body seen from the front, an encoder reading it from behind: the probe starts the fit
    from the encoder's reading and from it turned by pi, and keeps the front."""
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    norm = Normalisation()
    seq0, _ = synthesize(
        _static_motion(_dec, 0.0), _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=0)
    )
    front = capture(
        seq0,
        prior,
        _encoder_reading(prior, 0.0, (0.0, 0.0)),
        norm,
        _dec,
        _dec,
        CaptureSettings(iters=0, refine_iters=0, headings=1, flip_probe_iters=0),
        seq0.timestamps,
        progress=False,
    )
    motion = replace(
        _static_motion(_dec, 0.0), rotations=front.rotations.astype(np.float32), trans=front.trans.astype(np.float32)
    )
    seq, gt = synthesize(motion, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=1))
    backwards = _encoder_reading(prior, math.pi, (0.0, 0.0))
    base = dict(surface_samples=600, fit_points=300, iters=30, refine_iters=0, headings=1)
    kinds = {  # without the probe, with it, and the encoder alone (no steps: its readings compared as they are)
        "plain": {"flip_probe_iters": 0},
        "probed": {"flip_probe_iters": 10},
        "alone": {"flip_probe_iters": 10, "iters": 0},
    }
    fit = {
        k: capture(
            seq, prior, backwards, norm, _dec, _dec, CaptureSettings(**{**base, **kw}), gt["timestamps"], progress=False
        )
        for k, kw in kinds.items()
    }
    assert _root_yaw_error_deg(fit["plain"], gt) > 120
    for k in ("probed", "alone"):
        assert _root_yaw_error_deg(fit[k], gt) < 30 and fit[k].orientation_margin[0] > 0.05


def test_flip_probe_fits_the_other_facing_when_the_heading_search_turned_every_start_one_way(_dec, monkeypatch):
    """A heading search that turns every start to the back (as it can when the Chamfer before any
    step prefers it): the probe then also fits the best start turned round about its root, so a
    facing the other way is compared, the front is kept and the margin is known (it was NaN, no
    warning, the body back to front)."""
    from primocap.capture.capture import WindowFit
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    norm = Normalisation()
    seq0, _ = synthesize(
        _static_motion(_dec, 0.0), _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=0)
    )
    s0 = CaptureSettings(iters=0, refine_iters=0, headings=1, flip_probe_iters=0)
    front = capture(seq0, prior, _encoder_reading(prior, 0.0, (0.0, 0.0)), norm, _dec, _dec, s0, seq0.timestamps)
    motion = replace(
        _static_motion(_dec, 0.0), rotations=front.rotations.astype(np.float32), trans=front.trans.astype(np.float32)
    )
    seq, gt = synthesize(motion, _dec, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=1))
    real = WindowFit.pick_heading

    def to_the_back(self, candidates, gen):  # a search (candidates > 1) always lands facing pi
        if candidates > 1:
            with torch.no_grad():
                self.yaw.fill_(math.pi - self.flip)
            candidates = 1
        return real(self, candidates, gen)

    monkeypatch.setattr(WindowFit, "pick_heading", to_the_back)
    s = CaptureSettings(surface_samples=600, fit_points=300, iters=30, refine_iters=0, flip_probe_iters=10)
    fit = capture(seq, prior, _encoder_reading(prior, 0.0, (0.0, 0.0)), norm, _dec, _dec, s, gt["timestamps"])
    assert _root_yaw_error_deg(fit, gt) < 30
    assert np.isfinite(fit.orientation_margin[0]) and fit.orientation_margin[0] > 0.05


def test_capture_of_a_streamed_file_equals_in_memory(models, _dec, tmp_path):
    """read_sequence(stream=True) (what the CLI uses) gives the same capture as the whole input in memory."""
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.io.pointclouds import LazyFrames, read_sequence, write_sequence

    prior, enc, norm, _ = models
    seq, _ = synthesize(
        _static_motion(_dec, 0.5, T=31), _dec, SynthSettings(points=200, fps=10.0, start=0.0, duration=3.0, seed=1)
    )
    path = write_sequence(tmp_path / "s.npz", seq)
    lazy = read_sequence(path, stream=True)
    assert isinstance(lazy.points, LazyFrames)
    s = CaptureSettings(
        iters=3, refine_iters=2, flip_probe_iters=1, surface_samples=300, fit_points=100, window_s=1.5, overlap_s=0.5
    )
    a = capture(read_sequence(path), prior, enc, norm, _dec, _dec, s, seq.timestamps, progress=False)
    b = capture(lazy, prior, enc, norm, _dec, _dec, s, seq.timestamps, progress=False)
    assert len(a.window_starts) > 1
    np.testing.assert_allclose(b.rotations, a.rotations, atol=1e-6)
    np.testing.assert_allclose(b.trans, a.trans, atol=1e-6)
    assert b.chamfer_mm == pytest.approx(a.chamfer_mm)


def test_knot_interp_matches_numpy():
    from primocap.capture.capture import knot_interp

    g = torch.Generator().manual_seed(0)
    v = torch.randn(5, 2, 3, generator=g, dtype=torch.float64)
    t = torch.tensor([-0.5, 0.0, 0.1, 0.25, 0.6, 0.99, 1.0, 2.0], dtype=torch.float64)
    out = knot_interp(v, t)
    xs = np.linspace(0, 1, 5)
    ref = np.stack([[np.interp(t.numpy(), xs, v[:, a, b].numpy()) for b in range(3)] for a in range(2)]).transpose(
        2, 0, 1
    )
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-12)
    assert torch.autograd.gradcheck(lambda x: knot_interp(x, t[1:-1]), (v.clone().requires_grad_(True),))


# -- windows ---------------------------------------------------------------------------------


def test_plan_windows_long_input():
    t = np.linspace(0, 10, 101)
    w = plan_windows(t, 4.0, 1.0)
    assert len(w) == 3
    assert w[0][0] == pytest.approx(0.0) and w[-1][1] == pytest.approx(10.0)
    for a, b in w:
        assert b - a == pytest.approx(4.0)
    for (a0, b0), (a1, b1) in zip(w, w[1:]):
        assert a1 > a0 and b0 - a1 >= 1.0 - 1e-9  # overlap at least the requested one
    np.testing.assert_allclose(w, [(0, 4), (3, 7), (6, 10)])


@pytest.mark.parametrize("end", [6.0, 7.3, 11.0, 30.0, 61.7])
def test_plan_windows_cover(end):
    t = np.linspace(0.5, end, 50)
    w = plan_windows(t, 4.0, 1.0)
    assert w[0][0] == pytest.approx(0.5) and w[-1][1] == pytest.approx(end)
    for (a0, b0), (a1, b1) in zip(w, w[1:]):
        assert b0 - a1 >= 1.0 - 1e-9 and b0 - a1 < 4.0
    # linear cost: about (end - start) / (window - overlap) windows
    assert len(w) <= int(np.ceil((end - 0.5 - 4.0) / 3.0)) + 1


def test_plan_windows_short_input():
    assert plan_windows(np.array([1.0, 2.0, 3.5]), 4.0, 1.0) == [(1.0, 3.5)]
    assert plan_windows(np.linspace(0, 5, 10), 4.0, 1.0) == [(0.0, 5.0)]  # up to 1.25 windows
    assert len(plan_windows(np.linspace(0, 5.1, 10), 4.0, 1.0)) == 2


def test_plan_windows_bad_overlap():
    with pytest.raises(PrimocapError):
        plan_windows(np.linspace(0, 10, 10), 4.0, 4.0)


@pytest.mark.parametrize("end,window,overlap", [(10.0, 4.0, 1.0), (11.0, 4.0, 1.0), (9.0, 2.0, 0.5), (3.0, 4.0, 1.0)])
def test_blend_weights(end, window, overlap):
    t = np.linspace(0, end, 2001)
    w = plan_windows(t, window, overlap)
    W = blend_weights(t, w, overlap)
    assert W.shape == (len(w), len(t))
    assert (W >= 0).all()
    np.testing.assert_allclose(W.sum(0), 1.0, atol=1e-9)
    for k, (a, b) in enumerate(w):
        outside = (t < a - 1e-9) | (t > b + 1e-9)
        assert (W[k, outside] == 0).all()
    # the cross-fade is continuous: no step larger than the ramp slope allows
    dt = t[1] - t[0]
    assert np.abs(np.diff(W, axis=1)).max() <= 2 * dt / overlap + 1e-3
    # away from the overlaps a single window has all the weight
    if len(w) > 1:
        mid0 = (w[0][0] + w[1][0]) / 2
        k = np.argmin(np.abs(t - mid0))
        assert W[0, k] == pytest.approx(1.0)


def test_blend_weights_outside_span_is_zero():
    w = [(0.0, 4.0), (3.0, 7.0)]
    W = blend_weights(np.array([-1.0, 8.0]), w, 1.0)
    assert (W == 0).all()


# -- output timestamps -----------------------------------------------------------------------


def _tiny_seq(t):
    rng = np.random.default_rng(0)
    return sequence_from_arrays([rng.normal(size=(10, 3)).astype(np.float32) * 0.3 for _ in t], np.asarray(t, float))


def test_output_timestamps_fps():
    s = _tiny_seq([0.5, 1.0, 2.5])
    t = output_timestamps(s, 30.0, None)
    np.testing.assert_allclose(t, 0.5 + np.arange(61) / 30.0)
    t = output_timestamps(s, 4.0, None)
    np.testing.assert_allclose(t, [0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5])


@pytest.mark.parametrize("fps", [0.0, -5.0, float("nan"), float("inf"), None])
def test_output_timestamps_bad_fps(fps):
    with pytest.raises(PrimocapError, match="fps"):
        output_timestamps(_tiny_seq([0.0, 1.0]), fps, None)


def test_output_timestamps_explicit():
    s = _tiny_seq([0.0, 1.0, 2.0])
    t = output_timestamps(s, None, np.array([0.25, -3.0, 5.0]))
    np.testing.assert_allclose(t, [0.25, 0.0, 2.0])  # clamped into the input span
    for bad in (np.array([]), np.array([0.1, np.nan]), np.zeros((2, 2))):
        with pytest.raises(PrimocapError):
            output_timestamps(s, 30.0, bad)


def _window_of_posed_clouds(body, pose: dict, s: CaptureSettings, shape: torch.Tensor | None = None):
    """A tiny untrained prior, and the window fit (``s``, no encoder) of 1 s of clouds of the
    prior's decoded static body (the mean one, or of ``shape`` (S,)) with the joints of ``pose``
    (joint index -> (3, 3) rotation) set -> (prior, WindowFit, the clouds' rotations (T, J, 3, 3))."""
    from dataclasses import replace

    from primocap.capture.capture import WindowFit
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(body.modelled_indices), shape_dim=body.shape_dim)).eval()
    for p in prior.parameters():
        p.requires_grad_(False)
    motion = _static_motion(body, 0.0)
    norm = Normalisation()
    seq0, _ = synthesize(motion, body, SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=0))
    start = capture(
        seq0,
        prior,
        None,
        norm,
        body,
        body,
        CaptureSettings(iters=0, refine_iters=0, headings=1, read_height=False),  # the body as decoded
        motion.timestamps,
        progress=False,
    )
    R = start.rotations.copy()
    for j, rot in pose.items():
        R[:, j] = rot.numpy()
    shape = motion.shape if shape is None else shape.numpy()
    seq, _ = synthesize(
        replace(motion, rotations=R.astype(np.float32), trans=start.trans.astype(np.float32), shape=shape),
        body,
        SynthSettings(points=300, fps=10.0, start=0.0, duration=1.0, seed=1),
    )
    f = WindowFit(
        prior, None, body, norm, seq, np.arange(seq.num_frames), float(seq.timestamps[0]), float(seq.timestamps[-1]), s
    )
    return prior, f, R


def test_unfold_probe_straightens_a_folded_forearm_and_keeps_a_bent_one(_dec):
    """Clouds of a body with the left forearm straight and the right one bent; the fit starts
    with the left forearm folded back (through the residual) and the right one as in the clouds:
    the unfold probe straightens the left and keeps the right."""

    import roma

    from primocap.capture.capture import unfold_joints
    from primocap.geometry.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle

    left, right = _dec.joint_names.index("LeftForeArm"), _dec.joint_names.index("RightForeArm")
    bent = axis_angle_to_rotmat(torch.tensor([0.0, 1.4, 0.0]))
    fold = axis_angle_to_rotmat(torch.tensor([0.0, 0.0, 2.8]))
    s = CaptureSettings(surface_samples=600, fit_points=300, headings=1)
    prior, f, _ = _window_of_posed_clouds(_dec, {left: torch.eye(3), right: bent}, s)
    mod = _dec.modelled_indices
    jl, jr = mod.index(left), mod.index(right)
    assert unfold_joints(_dec, s.unfold_labels) == sorted([jl, jr])
    with torch.no_grad():  # the fit's start: left forearm folded, right as in the clouds
        tk = torch.linspace(0, 1, len(f.dpose))
        Rk = prior.decoder(f.z[None], f.beta[None], tk[None]).rotations[0]
        f.dpose[:, jl] = rotmat_to_axis_angle(Rk[:, jl].transpose(-1, -2) @ fold)
        f.dpose[:, jr] = rotmat_to_axis_angle(Rk[:, jr].transpose(-1, -2) @ bent)
    f.use_residual = True

    def err(j, target):
        with torch.no_grad():
            Rf, _ = f.decode(f.t_in)
        return float(roma.rotmat_geodesic_distance(Rf[:, j], target.expand_as(Rf[:, j])).max()) * 57.2958

    assert err(left, torch.eye(3)) > 150 and err(right, bent) < 5  # the start is as described
    groups = [{"params": [f.z], "lr": 0.0}, {"params": [f.dpose, f.dtrans], "lr": 0.0}]
    hist, _ = f._probe_unfold(groups, 0, torch.Generator().manual_seed(0), None)
    assert hist == []
    assert err(left, torch.eye(3)) < 5, "the folded left forearm was not straightened"
    assert err(right, bent) < 5, "the bent right forearm that matches the clouds was not kept"


@pytest.mark.parametrize("limbs", [("legs",), ("arms", "legs"), (), ("arms",)])
def test_swap_probe_exchanges_a_gait_fitted_with_its_legs_swapped(_dec, limbs):
    """Clouds of a body with the left thigh raised forward and the right leg straight; the fit
    starts with the legs the other way round (through the residual). With the legs in
    ``swap_limbs`` the probe exchanges them (each leg joint takes its twin's mirrored rotation);
    without, the start stays."""

    import roma

    from primocap.capture.capture import limb_twins
    from primocap.geometry.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle

    at = {lab: _dec.joint_names.index(n) for n, lab in _dec.semantic.items()}
    left, right = at["l_thigh"], at["r_thigh"]
    raised = axis_angle_to_rotmat(torch.tensor([-1.2, 0.0, 0.0]))
    s = CaptureSettings(surface_samples=600, fit_points=300, headings=1, unfold=False, swap_limbs=limbs)
    prior, f, R = _window_of_posed_clouds(_dec, {left: raised, right: torch.eye(3)}, s)
    mod = _dec.modelled_indices
    legs, twins = limb_twins(_dec, "legs")
    assert mod.index(left) in legs and twins[legs.index(mod.index(left))] == mod.index(right)
    assert all(twins[legs.index(t)] == j for j, t in zip(legs, twins))  # every twin's twin is itself
    with torch.no_grad():  # the fit's start: every leg joint as its twin in the clouds
        tk = torch.linspace(0, 1, len(f.dpose))
        Rk = prior.decoder(f.z[None], f.beta[None], tk[None]).rotations[0]
        Rgt = torch.as_tensor(R[0, mod])
        M = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))  # the sagittal mirror, written out
        for j, t in zip(legs, twins):
            f.dpose[:, j] = rotmat_to_axis_angle(Rk[:, j].transpose(-1, -2) @ (M @ Rgt[t] @ M))
    f.use_residual = True

    def err(j, target):
        with torch.no_grad():
            Rf, _ = f.decode(f.t_in)
        return float(roma.rotmat_geodesic_distance(Rf[:, j], target.expand_as(Rf[:, j])).max()) * 57.2958

    assert err(left, torch.eye(3)) < 5 and err(right, raised) < 5  # the start is as described
    groups = [{"params": [f.z], "lr": 0.0}, {"params": [f.dpose, f.dtrans], "lr": 0.0}]
    hist, _ = f._probe_unfold(groups, 0, torch.Generator().manual_seed(0), None)
    assert hist == []
    if "legs" in limbs:
        assert err(left, raised) < 5 and err(right, torch.eye(3)) < 5, "the swapped legs were not exchanged"
    else:
        assert err(left, torch.eye(3)) < 5 and err(right, raised) < 5, "without the legs in swap_limbs they must stay"


def test_unfold_settings_refused(models, seq, _dec, _full):
    prior, enc, norm, _ = models
    with pytest.raises(PrimocapError, match="unfold_probe_iters must be >= 0"):
        capture(
            seq, prior, enc, norm, _dec, _full, CaptureSettings(unfold_probe_iters=-1), seq.timestamps, progress=False
        )
    with pytest.raises(PrimocapError, match="unfold_group_s must be > 0"):
        capture(seq, prior, enc, norm, _dec, _full, CaptureSettings(unfold_group_s=0.0), seq.timestamps, progress=False)
    with pytest.raises(PrimocapError, match="unknown swap_limbs entry 'hands'"):
        capture(
            seq, prior, enc, norm, _dec, _full, CaptureSettings(swap_limbs=("hands",)), seq.timestamps, progress=False
        )
    with pytest.raises(PrimocapError, match="at most 4 unfold joints"):
        capture(
            seq,
            prior,
            enc,
            norm,
            _dec,
            _full,
            CaptureSettings(unfold_joints=("l_forearm", "r_forearm", "l_shin", "r_shin", "l_hand")),
            seq.timestamps,
            progress=False,
        )
    with pytest.raises(PrimocapError, match="unknown unfold label 'l_elbow'"):
        capture(
            seq,
            prior,
            enc,
            norm,
            _dec,
            _full,
            CaptureSettings(unfold_joints=("l_elbow",)),
            seq.timestamps,
            progress=False,
        )


def test_capture_on_a_body_without_forearm_labels_skips_the_unfold_probe():
    """The default unfold labels are skipped on a body that has no such joints (no error)."""
    from primocap.body.synthetic import make_tiny_body
    from primocap.capture.capture import unfold_joints
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    body = make_tiny_body()
    body.semantic = {k: v for k, v in body.semantic.items() if "forearm" not in v}
    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(body.modelled_indices), shape_dim=body.shape_dim)).eval()
    rng = np.random.default_rng(0)
    seq = sequence_from_arrays(
        [rng.normal(size=(60, 3)).astype(np.float32) * 0.3 for _ in range(6)], np.arange(6) / 10.0
    )
    s = CaptureSettings(iters=2, refine_iters=2, headings=1, surface_samples=100, fit_points=60, report_points=60)
    assert unfold_joints(body, s.unfold_labels) == []
    res = capture(seq, prior, None, Normalisation(), body, body, s, seq.timestamps, progress=False)
    assert np.isfinite(res.chamfer_mm) and len(res.history[0]) == 4


def test_capture_reports_the_orientation_margin_and_warns_when_small(models, seq, _dec, _full):
    """Each window records how clearly front/back won; below ``margin_warn`` capture warns."""

    prior, enc, norm, _ = models
    s = CaptureSettings(iters=4, refine_iters=0, flip_probe_iters=2, surface_samples=300, margin_warn=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning at a zero threshold
        res = capture(seq, prior, enc, norm, _dec, _full, s, output_timestamps(seq, 10.0, None), progress=False)
    assert res.orientation_margin.shape == (len(res.window_starts),) and np.all(res.orientation_margin >= 0)
    with pytest.warns(UserWarning, match="back to front"):
        capture(
            seq,
            prior,
            enc,
            norm,
            _dec,
            _full,
            replace(s, margin_warn=1e9),
            output_timestamps(seq, 10.0, None),
            progress=False,
        )
    res = capture(
        seq,
        prior,
        enc,
        norm,
        _dec,
        _full,
        replace(s, flip_probe_iters=0),
        output_timestamps(seq, 10.0, None),
        progress=False,
    )
    assert np.isnan(res.orientation_margin).all()


def test_heading_encoder_starts_include_the_first_reading_turned_round(_dec):
    """Starts: reading 1, reading 2 (h + pi, its own codes), and reading 1 with the body turned
    round about its root (a person walking backwards); the last one only with flip_first_reading."""
    from primocap.capture.capture import WindowFit, start_count
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    seq, _ = synthesize(_static_motion(_dec, 0.0), _dec, SynthSettings(points=100, fps=10.0, duration=1.0, seed=0))
    enc = _encoder_reading(prior, 0.5, (0.0, 0.0))
    idx = np.arange(seq.num_frames)
    t0, t1 = float(seq.timestamps[0]), float(seq.timestamps[-1])
    f = WindowFit(prior, enc, _dec, Normalisation(), seq, idx, t0, t1, CaptureSettings(heading_readings=2))
    (z1, h1, c1, f1), (z2, h2, _, f2), (z3, h3, c3, f3) = f.starts
    assert (h1, f1) == pytest.approx((0.5, 0.0)) and (h2, f2) == pytest.approx((0.5 + math.pi, 0.0))
    assert h3 == h1 and f3 == pytest.approx(math.pi) and torch.equal(z3, z1) and torch.equal(c3, c1)
    assert not torch.equal(z2, z1)  # reading 2 has codes of its own
    two = CaptureSettings(heading_readings=2, flip_first_reading=False)
    off = WindowFit(prior, enc, _dec, Normalisation(), seq, idx, t0, t1, two)
    assert len(off.starts) == 2
    assert start_count(enc, CaptureSettings(heading_readings=2)) == 3 and start_count(enc, two) == 2
    default = WindowFit(prior, enc, _dec, Normalisation(), seq, idx, t0, t1, CaptureSettings())
    assert len(default.starts) == start_count(enc, CaptureSettings()) == 5  # and the two quarter turns


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"flip_probe_iters": 0},
        {"refine_iters": 0},
        {"iters": 1, "flip_probe_iters": 5},
        {"unfold": False},
        {"swap_limbs": ()},
        {"unfold": False, "swap_limbs": ()},
        {"swap_limbs": ("legs", "arms")},
        {"flip_recheck_margin": 1e9},
        {"flip_recheck_margin": 1e9, "flip_recheck_iters": 0},
        {"flip_recheck_margin": 1e9, "iters": 3},
        {"flip_confirm_margin": 1e9},
        {"flip_confirm_margin": 1e9, "flip_recheck_margin": 1e9},
    ],
)
def test_stage_steps_count_every_optimiser_step(models, seq, _dec, kw):
    """The progress bar's total (stage_steps, per stage) is the number of optimiser steps the
    stages run, plus the runner-up's steps when the front/back margin is small enough for a
    recheck (the bar's total grows by them); the history has one entry per step of the kept
    hypothesis."""
    from primocap.capture.capture import STAGES, WindowFit, probe_combinations, stage_steps, start_count

    prior, enc, norm, _ = models
    base = {
        "iters": 4,
        "refine_iters": 3,
        "flip_probe_iters": 2,
        "unfold_probe_iters": 1,
        "flip_recheck_margin": 0.0,
        "flip_confirm_margin": 0.0,
        "heading_readings": 2,  # one facing other than the kept one: one runner-up confirmed
    }
    s = replace(CaptureSettings(**{**base, **kw}), surface_samples=200, fit_points=100)
    f = WindowFit(prior, enc, _dec, norm, seq, np.arange(seq.num_frames), seq.timestamps[0], seq.timestamps[-1], s)
    steps = stage_steps(s, start_count(enc, s), probe_combinations(_dec, s))

    class Bar:
        n, total = 0, sum(steps.values())

        def update(self):
            self.n += 1

        def set_postfix(self, **_):
            pass

    bar = Bar()
    hist = f.optimise(bar)
    assert list(steps) == [stage.__name__ for stage in STAGES]
    probe = min(s.flip_probe_iters, s.iters)
    recheck = min(s.flip_recheck_iters, s.iters - probe) if s.flip_recheck_margin > 1 and probe > 0 else 0
    confirm = s.iters - probe - recheck + steps["refine"] if s.flip_confirm_margin > 1 else 0
    assert bar.n == bar.total == sum(steps.values()) + recheck + confirm
    assert len(hist) == s.iters + s.refine_iters


def test_floor_weight_keeps_the_body_above_the_floor(models, seq, _dec, _full):
    """With a floor 10 cm above the input's lowest points, floor_weight lifts the fitted body out
    of it; floor_weight 0 (the default) ignores the floor, bit for bit."""
    from primocap.geometry.scene import Plane

    prior, enc, norm, _ = models
    floor = Plane(np.array([0.0, 0.0, 1.0]), float(min(p[:, 2].min() for p in seq.points)) + 0.10)
    s = CaptureSettings(
        iters=20, refine_iters=0, flip_probe_iters=2, surface_samples=300, fit_points=200, lr_offset=0.05
    )

    def depth_below(res):
        with torch.no_grad():
            V = _dec(torch.as_tensor(res.shape)[None], torch.as_tensor(res.rotations), torch.as_tensor(res.trans))
        return float(torch.relu(floor.offset - V.vertices[..., 2]).mean())

    t = seq.timestamps
    plain = capture(seq, prior, enc, norm, _dec, _full, s, t, progress=False)
    ignored = capture(seq, prior, enc, norm, _dec, _full, s, t, progress=False, floor=floor)
    np.testing.assert_array_equal(plain.trans, ignored.trans)
    lifted = capture(seq, prior, enc, norm, _dec, _full, replace(s, floor_weight=30.0), t, progress=False, floor=floor)
    assert depth_below(lifted) < 0.5 * depth_below(plain), (depth_below(lifted), depth_below(plain))
    with pytest.raises(PrimocapError, match="--floor-weight must be >= 0"):
        capture(seq, prior, enc, norm, _dec, _full, replace(s, floor_weight=-1.0), t, progress=False, floor=floor)


def test_models_capture_uses_each_priors_normalisation(monkeypatch):
    """The single-code baseline decodes with its own prior's normalisation, the method with the
    prior's (priors normalised differently may be compared side by side)."""
    import primocap.capture.capture as cap
    from primocap.evaluate.models import Models

    seen = []
    monkeypatch.setattr(cap, "capture", lambda seq, prior, enc, norm, *a, **k: seen.append((prior, enc, norm)))
    own, other = Normalisation(), Normalisation(height_ref=0.85)
    models = Models("prior", "encoder", own, None, "body", "body_full", single_code="m1", single_norm=other)
    models.capture(None, None, None)
    models.capture(None, None, None, single_code=True)
    assert seen == [("prior", "encoder", own), ("m1", None, other)]


def test_front_back_recheck_decides_a_near_tie(_dec, monkeypatch):
    """Scripted fitted Chamfers: after the probe the first start leads the best start facing the
    other way by 0.2 % (a near tie); both go on for ``flip_recheck_iters`` steps, where the other
    does better, so it is kept, with the margin of the recheck. With the recheck off, or a margin
    above ``flip_recheck_margin``, the first comparison stands."""
    from primocap.capture.capture import WindowFit
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    seq, _ = synthesize(_static_motion(_dec, 0.0), _dec, SynthSettings(points=100, fps=10.0, duration=1.0, seed=0))
    enc = _encoder_reading(prior, 0.5, (0.0, 0.0))
    idx = np.arange(seq.num_frames)

    def fit(script, **kw):
        s = CaptureSettings(headings=1, iters=40, flip_probe_iters=20, surface_samples=100, heading_readings=2, **kw)
        f = WindowFit(
            prior, enc, _dec, Normalisation(), seq, idx, float(seq.timestamps[0]), float(seq.timestamps[-1]), s
        )
        calls = []

        def run(self, opt, iters, gen, bar):
            calls.append(iters)
            return [script[len(calls) - 1]] * iters

        monkeypatch.setattr(WindowFit, "_run", run)
        h, _ = f._probe_flips([{"params": f._variables()}], 20, s.flip_recheck_iters, None, None)
        return f, calls, h

    # starts: reading 1 (facing h), reading 2 (h + pi), reading 1 turned round (h + pi)
    near_tie = [10.0, 10.02, 10.5, 12.0, 9.0]
    f, calls, h = fit(near_tie)
    assert calls == [20, 20, 20, 20, 20] and len(h) == 40  # the kept start's probe and recheck steps
    assert f.flip == f.starts[1][3] and torch.equal(f.z0, f.starts[1][0])  # reading 2 kept
    assert f.orientation_margin == pytest.approx((12.0 - 9.0) / 9.0)
    f, calls, h = fit(near_tie, flip_recheck_iters=0)
    assert calls == [20, 20, 20] and len(h) == 20 and torch.equal(f.z0, f.starts[0][0])
    assert f.orientation_margin == pytest.approx(0.002)
    f, calls, h = fit([10.0, 12.0, 13.0])  # a 20 % margin: no recheck
    assert calls == [20, 20, 20] and len(h) == 20 and torch.equal(f.z0, f.starts[0][0])


def _scripted_fit(monkeypatch, prior, enc, body, seq, s, probe_scores, final_scores, check_probe=None, patch=False):
    """Run a window's stages with scripted Chamfers: each optimiser run returns the next of
    ``probe_scores`` (then 1.0) and marks z with its call number; each ``fit_score`` is the next
    of ``final_scores``. -> (the fit, the step count of every run, the state after the last
    stage, z's mark before the refinement's last steps). ``check_probe(f)`` runs after the probe;
    ``patch``: the window is a patch."""
    from primocap.capture.capture import FitState, WindowFit, confirm_orientation, fit_latent, refine, settle

    t_a, t_b = float(seq.timestamps[0]), float(seq.timestamps[-1])
    f = WindowFit(prior, enc, body, Normalisation(), seq, np.arange(seq.num_frames), t_a, t_b, s)
    f.is_patch = patch
    calls, finals = [], list(final_scores)

    def run(self, opt, iters, gen, bar, decay=1.0, average=0.0, span=None):
        calls.append(iters)
        with torch.no_grad():  # each run leaves its own mark on z
            self.z.fill_(float(len(calls)))
        return [probe_scores[len(calls) - 1] if len(calls) <= len(probe_scores) else 1.0] * iters

    monkeypatch.setattr(WindowFit, "_run", run)
    monkeypatch.setattr(WindowFit, "fit_score", lambda self, draws=4: finals.pop(0))
    groups = [{"params": [v], "lr": 0.0} for v in (f.z, f.beta, f.offset, f.yaw)]
    st = FitState(gen=torch.Generator().manual_seed(0), groups=groups)
    st.history, st.opt = f._probe_flips(st.groups, s.flip_probe_iters, s.flip_recheck_iters, None, None)
    if check_probe is not None:
        check_probe(f)
    st = confirm_orientation(f, refine(f, fit_latent(f, st, None), None), None)
    mark = float(f.z.detach().flatten()[0])  # the fit kept, before the refinement's last steps
    return f, calls, settle(f, st, None), mark


def test_front_back_confirmation_carries_the_runner_up_into_the_refinement(_dec, monkeypatch):
    """Scripted fitted Chamfers: the first start wins the probe by 20 % (no recheck); under
    ``flip_confirm_margin`` the best start facing the other way is carried through the latent
    fit and the refinement's first steps as well, ends them nearer its points and is kept (the
    refinement's last steps are its own), with the margin of that comparison and every variable of
    its own fit. With the confirmation off, or a margin above it, or in a patch (unless
    ``patch_confirm``), the probe's choice stands and nothing more runs."""
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    seq, _ = synthesize(_static_motion(_dec, 0.0), _dec, SynthSettings(points=100, fps=10.0, duration=1.0, seed=0))
    enc = _encoder_reading(prior, 0.5, (0.0, 0.0))

    def fit(probe_scores, final_scores, patch=False, **kw):
        s = CaptureSettings(
            headings=1,
            iters=40,
            flip_probe_iters=20,
            refine_iters=10,
            unfold=False,
            swap_limbs=(),
            heading_readings=2,
            **kw,
        )
        return _scripted_fit(monkeypatch, prior, enc, _dec, seq, s, probe_scores, final_scores, patch=patch)

    # starts: reading 1 (facing h), reading 2 (h + pi), reading 1 turned round (h + pi); the
    # probe: 10, 12, 13 mm -> reading 1 by 20 %; its latent fit and the refinement's first 5 steps
    # (calls 4, 5; the last 5 are averaged), then the runner-up's (6, 7), then the last 5 (8)
    f, calls, st, mark = fit([10.0, 12.0, 13.0], [9.0, 6.0])
    assert calls == [20, 20, 20, 20, 5, 20, 5, 5]
    assert f.flip == f.starts[1][3] and torch.equal(f.z0, f.starts[1][0])  # reading 2 kept
    assert mark == 7.0 and len(st.history) == 50  # its own fit and history
    assert f.orientation_margin == pytest.approx((9.0 - 6.0) / 6.0)
    f, calls, st, mark = fit([10.0, 12.0, 13.0], [6.0, 9.0])  # the probe's choice confirmed
    assert calls == [20, 20, 20, 20, 5, 20, 5, 5] and torch.equal(f.z0, f.starts[0][0])
    assert mark == 5.0 and len(st.history) == 50 and f.flip == f.starts[0][3]
    assert f.orientation_margin == pytest.approx(0.5)
    f, calls, st, mark = fit([10.0, 12.0, 13.0], [], flip_confirm_margin=0.0)
    assert calls == [20, 20, 20, 20, 5, 5] and f.orientation_margin == pytest.approx(0.2)
    f, calls, st, mark = fit([10.0, 20.0, 30.0], [])  # won by 100 %: no confirmation
    assert calls == [20, 20, 20, 20, 5, 5] and f.orientation_margin == pytest.approx(1.0)
    f, calls, st, mark = fit([10.0, 12.0, 13.0], [], patch=True)  # a patch: none by default
    assert calls == [20, 20, 20, 20, 5, 5] and f.orientation_margin == pytest.approx(0.2)
    f, calls, st, mark = fit([10.0, 12.0, 13.0], [9.0, 6.0], patch=True, patch_confirm=True)
    assert calls == [20, 20, 20, 20, 5, 20, 5, 5] and torch.equal(f.z0, f.starts[1][0])


def test_quarter_turn_readings_carry_every_close_facing_through_the_confirmation(_dec, monkeypatch):
    """Scripted fitted Chamfers with ``heading_readings`` 4: the starts are the two front/back
    readings, the first turned round, then the two quarter turns (facing h, h + pi, h + pi,
    h + pi / 2, h + 3 pi / 2). The probe ranks them 10, 11.5, 13, 11.2, 14 mm: the rivals are the
    best start of each other facing (the quarter turn h + pi / 2, the reading h + pi, the turn
    h + 3 pi / 2; the start turned round faces as the reading h + pi and is not one). The two
    within ``flip_confirm_margin`` of the winner go through the latent fit and the refinement's
    first steps, and the one then nearest its points is kept with every variable of its own fit,
    whether it ran last or not; the margin is the best against the next."""
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.config import preset
    from primocap.model.prior import MotionPrior

    torch.manual_seed(0)
    prior = MotionPrior(preset("tiny", num_joints=len(_dec.modelled_indices), shape_dim=_dec.shape_dim)).eval()
    seq, _ = synthesize(_static_motion(_dec, 0.0), _dec, SynthSettings(points=100, fps=10.0, duration=1.0, seed=0))
    enc = _encoder_reading(prior, 0.5, (0.0, 0.0))
    probe_scores = [10.0, 11.5, 13.0, 11.2, 14.0]

    def probe_rivals(f):
        assert [k for k, _, _ in f.rivals] == [3, 1, 4]
        assert [m for _, _, m in f.rivals] == pytest.approx([0.12, 0.15, 0.4])

    def fit(final_scores):
        s = CaptureSettings(
            headings=1, iters=40, flip_probe_iters=20, refine_iters=10, unfold=False, swap_limbs=(), heading_readings=4
        )
        return _scripted_fit(monkeypatch, prior, enc, _dec, seq, s, probe_scores, final_scores, probe_rivals)

    # probe (calls 1-5), the winner's latent fit and first refinement steps (6, 7), the quarter
    # turn's (8, 9), the reading h + pi's (10, 11), the refinement's last steps (12)
    f, calls, st, mark = fit([9.0, 7.0, 6.0])
    assert len(f.starts) == 5 and calls == [20] * 6 + [5, 20, 5, 20, 5, 5]
    assert torch.equal(f.z0, f.starts[1][0]) and f.flip == 0.0 and mark == 11.0 and len(st.history) == 50
    assert f.orientation_margin == pytest.approx(1.0 / 6.0)
    f, calls, st, mark = fit([9.0, 6.0, 7.0])  # the quarter turn, which ran before the last rival
    assert torch.equal(f.z0, f.starts[3][0]) and mark == 9.0 and len(st.history) == 50
    assert not torch.equal(f.starts[3][0], f.starts[1][0])
    assert f.orientation_margin == pytest.approx(1.0 / 6.0)


# -- patches: a poor stretch fitted again in a shorter window ---------------------------------


def test_poor_stretch_is_the_longest_run_above_the_ratio():
    t = np.arange(20) / 10
    cost = np.full(20, 10.0)
    assert poor_stretch(t, cost, 1.3, 0.3) is None  # nothing above the median
    cost[2:4] = 20  # 0.2 s: too short
    cost[12:17] = 14  # 0.5 s
    assert poor_stretch(t, cost, 1.3, 0.3) == (12, 16)
    assert poor_stretch(t, cost, 1.5, 0.3) is None  # 14 is under 1.5 x 10; the 20s too short
    assert poor_stretch(t, cost, 1.5, 0.2) == (2, 3)
    assert poor_stretch(t, cost, 1.3, 0.6) is None
    cost[12:17], cost[14:] = 10, 16  # the run reaches the last frame
    assert poor_stretch(t, cost, 1.3, 0.6) == (14, 19)
    assert poor_stretch(t[:2], cost[:2], 1.3, 0.1) is None  # too few frames to have a median


def test_patch_span_centres_on_the_stretch_inside_its_window():
    assert patch_span(0.0, 4.0, 1.5, 2.5, 2.0) == pytest.approx((1.0, 3.0))
    assert patch_span(0.0, 4.0, 3.0, 4.0, 2.0) == pytest.approx((2.0, 4.0))  # moved inside at the end
    assert patch_span(10.0, 14.0, 10.0, 10.4, 2.0) == pytest.approx((10.0, 12.0))
    assert patch_span(0.0, 4.0, 0.5, 3.0, 2.0) == pytest.approx((0.5, 3.0))  # a longer stretch: its length
    assert patch_span(0.0, 4.0, 0.2, 3.8, 2.0) is None  # most of the window
    assert patch_span(0.0, 2.0, 1.0, 2.0, 2.0) is None


def test_patch_weights_ramp_only_at_inner_ends():
    t = np.linspace(0, 4, 41)
    w = patch_weights(t, 2.0, 4.0, (1.0, 0.3), 0.0, 4.0)
    assert np.all(w[t < 2.0 - 1e-9] == 0) and np.all(w[t >= 3.0 - 1e-9] == 1)  # the input's end: no ramp
    np.testing.assert_allclose(w[(t >= 2.0) & (t <= 3.0)], np.linspace(0, 1, 11), atol=1e-9)
    w = patch_weights(t, 1.0, 3.0, (0.5, 0.25), 0.0, 4.0)
    assert (
        w[t == 2.0] == 1 and w[np.isclose(t, 1.2)] == pytest.approx(0.4) and w[np.isclose(t, 2.9)] == pytest.approx(0.4)
    )
    assert np.all(w[(t < 1.0 - 1e-9) | (t > 3.0 + 1e-9)] == 0)
    np.testing.assert_array_equal(patch_weights(t, 0.0, 1.0, (0.5, 0.5), 0.0, 4.0)[:3], 1.0)  # the input's start


def test_fit_patch_fits_the_poor_stretch_with_the_windows_body_shape(models, seq, _dec):
    """The last 0.8 s fit twice as badly: the patch spans them and the frame before, keeps the
    window's shape through its fit, and takes over at that frame; a flat cost gives no patch."""
    from primocap.capture.capture import WindowFit, finish_patch, plan_patch

    def fit_patch(f, cost, make_fit, s, seq, length):
        g = plan_patch(f, cost, make_fit, s, seq, length)
        if g is not None:
            g.optimise()
            finish_patch(f, g, s, seq)
        return g

    prior, enc, norm, _ = models
    s = CaptureSettings(iters=2, refine_iters=1, flip_probe_iters=1, surface_samples=300, fit_points=100)

    def make_fit(idx, a, b):
        f = WindowFit(prior, enc, _dec, norm, seq, idx, a, b, s)
        f.idx = idx
        return f

    t = seq.timestamps
    f = make_fit(np.arange(seq.num_frames), t[0], t[-1])
    f.optimise()
    with torch.no_grad():
        f.beta.add_(0.3)  # a shape of its own, which the patch must keep
    assert fit_patch(f, np.ones(seq.num_frames), make_fit, s, seq, 0.6) is None
    cost = np.ones(seq.num_frames)
    cost[-8:] = 2.0
    g = fit_patch(f, cost, make_fit, s, seq, 0.6)
    assert g.t_a == pytest.approx(t[-9]) and g.t_a + g.dur == pytest.approx(t[-1])
    np.testing.assert_array_equal(g.idx, np.arange(seq.num_frames - 9, seq.num_frames))
    assert g.shape_fixed and g.is_patch and not f.is_patch and torch.equal(g.beta, f.beta)
    assert g.patch_ramps == pytest.approx((0.1, 0.1)) and np.isfinite(g.patch_gain)
    # blended in from the frame before the stretch (the only one: its ramp centred there, kept
    # inside the patch) to the input's end
    assert g.blend == pytest.approx((t[-9], t[-1]))
    assert g.fit_pad is None  # its points are dropped once it is scored


def test_side_by_side_keeps_order_threads_and_errors():
    """side_by_side: results in the items' order, each job on one intra-op thread when there
    are more, the thread count restored after (an exception too), one item run in place."""
    from primocap.runtime import side_by_side

    n = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert side_by_side(lambda x: (x * x, torch.get_num_threads()), [3, 1, 2]) == [(9, 1), (1, 1), (4, 1)]
        assert torch.get_num_threads() == 2
        assert side_by_side(lambda x: torch.get_num_threads(), [0]) == [2]

        def boom(x):
            raise PrimocapError(f"job {x}")

        with pytest.raises(PrimocapError, match="job"):
            side_by_side(boom, [1, 2])
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(n)

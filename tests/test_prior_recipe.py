"""The prior's training recipe: canonical heading, time-anchored queries, joint loss, error split,
time-scaling augmentation, gradient shares, prior evaluation on a clip of exactly the window's length."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from primocap.body.metrics import full_rotations, motion_errors, posed_joints
from primocap.geometry.rotations import (
    axis_angle_to_rotmat,
    heading,
    rotation_z,
    rotmat_to_6d,
    sixd_to_rotmat,
    window_heading,
)
from primocap.model.config import Normalisation, PriorConfig, preset
from primocap.model.layers import SequenceToPrimitives, query_time_bias


def test_rotation_z_matches_axis_angle():
    a = torch.tensor([0.0, 0.3, -2.0, math.pi], dtype=torch.float64)
    ref = axis_angle_to_rotmat(torch.stack([torch.zeros_like(a), torch.zeros_like(a), a], -1))
    torch.testing.assert_close(rotation_z(a), ref, atol=1e-12, rtol=0)


def test_heading_of_a_turned_swing():
    """heading(R_z(a) @ swing about a horizontal axis) == a, for swings short of 90 degrees."""
    g = torch.Generator().manual_seed(0)
    a = (torch.rand(50, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    axis = torch.nn.functional.normalize(
        torch.cat([torch.randn(50, 2, generator=g, dtype=torch.float64), torch.zeros(50, 1, dtype=torch.float64)], -1),
        dim=-1,
    )
    swing = axis_angle_to_rotmat(axis * (torch.rand(50, 1, generator=g, dtype=torch.float64) * 1.2))
    h = heading(rotation_z(a) @ swing)
    torch.testing.assert_close(
        torch.atan2(torch.sin(h - a), torch.cos(h - a)), torch.zeros(50, dtype=torch.float64), atol=1e-9, rtol=0
    )


def test_window_heading_mean_and_spin_fallback():
    R = rotation_z(torch.tensor([0.1, 0.3, 0.5]))
    assert float(window_heading(R)) == pytest.approx(0.3, abs=1e-5)
    # across the +-pi seam the circular mean is still right
    assert abs(float(window_heading(rotation_z(torch.tensor([3.0, -3.0]))))) == pytest.approx(math.pi, abs=1e-5)
    spin = rotation_z(torch.linspace(0.2, 0.2 + 2 * math.pi, 33)[:-1])  # a full turn: headings cancel
    assert float(window_heading(spin)) == pytest.approx(0.2, abs=1e-5)


@pytest.mark.parametrize("canonical", [False, True])
def test_normalisation_window_round_trip(canonical):
    g = torch.Generator().manual_seed(1)
    n = 20
    root = rotation_z(torch.rand(n, generator=g) * 0.5 + 2.0) @ axis_angle_to_rotmat(
        torch.randn(n, 3, generator=g) * 0.1
    )
    trans = torch.randn(n, 3, generator=g) + torch.tensor([5.0, -3.0, 1.0])
    norm = Normalisation(canonical_heading=canonical)
    r2, trn, center, h = norm.window(root, trans)
    Rh = rotation_z(h)
    torch.testing.assert_close(trn * norm.trans_scale @ Rh.T + center, trans, atol=1e-5, rtol=0)
    torch.testing.assert_close(Rh @ r2, root, atol=1e-5, rtol=0)
    assert float(center[2]) == 0.0
    if canonical:
        assert abs(float(window_heading(r2))) < 1e-5 and abs(float(h) - 2.25) < 0.1
    else:
        assert float(h) == 0.0


def test_query_time_bias_values():
    t = torch.tensor([[0.0, 0.125, 0.5, 1.0]])
    b = query_time_bias(t, 4)
    assert b.shape == (1, 4, 4)
    assert float(b[0, 0, 1]) == pytest.approx(0.0)  # query 0's centre is 1/8
    assert float(b[0, 3, 3]) == pytest.approx(-((0.125 * 4) ** 2))
    assert float(b[0, 0, 3]) == pytest.approx(-((0.875 * 4) ** 2))
    assert torch.all(b <= 0)


def _seq(**kw):
    cfg = PriorConfig(
        num_primitives=3,
        latent_dim=4,
        d_model=16,
        num_heads=2,
        encoder_layers=1,
        decoder_layers=1,
        ff_dim=16,
        time_frequencies=3,
        **kw,
    )
    torch.manual_seed(0)
    return SequenceToPrimitives(5, cfg).eval()


@pytest.mark.parametrize("kw", [dict(query_time_bias=True, encoder_norm=True, encoder_time_frequencies=2), {}])
def test_sequence_to_primitives_padding_invariance(kw):
    """Padded frames change nothing, with the time bias given as a float mask too."""
    seq = _seq(**kw)
    g = torch.Generator().manual_seed(2)
    x, t = torch.randn(1, 6, 5, generator=g), torch.sort(torch.rand(1, 6, generator=g)).values
    mu, lv = seq(x, t)
    xp = torch.cat([x, torch.randn(1, 3, 5, generator=g) * 50], 1)
    tp = torch.cat([t, torch.rand(1, 3, generator=g)], 1)
    mask = torch.tensor([[True] * 6 + [False] * 3])
    mu2, lv2 = seq(xp, tp, mask)
    torch.testing.assert_close(mu2, mu, atol=1e-5, rtol=0)
    torch.testing.assert_close(lv2, lv, atol=1e-5, rtol=0)


def test_query_time_bias_ties_queries_to_their_segment():
    """With the bias, a change to the last segment's frames moves the last query's code more,
    relative to the first query's, than the same weights without the bias do."""
    seq = _seq(query_time_bias=True)
    t = torch.linspace(0, 1, 30)[None]
    x = torch.randn(1, 30, 5, generator=torch.Generator().manual_seed(3))
    x2 = x.clone()
    x2[:, t[0] > 0.7] += 3.0  # change the last segment only

    def ratio():
        with torch.no_grad():
            d = (seq(x2, t)[0] - seq(x, t)[0]).norm(dim=-1)[0]
        return float(d[2] / d[0])

    with_bias = ratio()
    seq.time_bias = False
    assert with_bias > 2 * ratio()


def test_encoder_norm_and_presets_state_dict():
    """The final encoder norm is a module only when asked for: a first-prior config loads unchanged."""
    old = {k: v for k, v in vars(preset("cpu-v1")).items()}
    assert (
        not any(old[k] for k in ("query_time_bias", "encoder_norm", "segment_time"))
        and old["encoder_time_frequencies"] is None
    )
    names = set(_seq(encoder_norm=True).state_dict()) - set(_seq().state_dict())
    assert names == {"encoder.norm.weight", "encoder.norm.bias"}


def test_posed_joints_match_the_body(anny_decimated):
    body = anny_decimated
    g = torch.Generator().manual_seed(4)
    J = len(body.modelled_indices)
    p6 = rotmat_to_6d(axis_angle_to_rotmat(torch.randn(2, 3, J, 3, generator=g) * 0.3))
    tr = torch.randn(2, 3, 3, generator=g) * 0.2
    beta = torch.randn(2, body.shape_dim, generator=g) * 0.5
    j = posed_joints(body, p6, tr, beta)
    R = full_rotations(p6.reshape(6, J, 6), body.modelled_indices, body.num_joints)
    ref = body(beta[:, None].expand(2, 3, -1).reshape(6, -1), R, tr.reshape(6, 3)).joints
    torch.testing.assert_close(j.reshape(6, -1, 3), ref, atol=1e-5, rtol=0)


def test_motion_errors_split(anny_decimated):
    """Identical motions: 0; a root turn alone: local 0, global > 0; a translation alone: root_mm equals it."""
    body = anny_decimated
    J = len(body.modelled_indices)
    g = torch.Generator().manual_seed(5)
    p6 = rotmat_to_6d(axis_angle_to_rotmat(torch.randn(1, 4, J, 3, generator=g) * 0.2))
    tr = torch.zeros(1, 4, 3)
    beta = torch.zeros(1, body.shape_dim)
    e = motion_errors(body, p6, tr, p6, tr, beta)
    assert max(e.values()) < 1e-3
    turned = p6.clone()
    turned[..., 0, :] = rotmat_to_6d(rotation_z(torch.tensor(0.5)) @ axis_angle_to_rotmat(torch.zeros(3)))
    e = motion_errors(body, turned, tr, p6, tr, beta)
    assert e["local_mm"] < 1e-3 and e["mpjpe_mm"] > 10 and e["root_mm"] < 1e-3
    e = motion_errors(body, p6, tr + torch.tensor([0.03, 0.0, 0.04]), p6, tr, beta)
    assert e["root_mm"] == pytest.approx(50.0, abs=1e-2) and e["mpjpe_mm"] == pytest.approx(50.0, abs=1e-2)
    assert e["local_mm"] < 1e-3 and e["root_deg"] < 1e-2
    R0 = axis_angle_to_rotmat(torch.tensor([0.0, 0.0, 0.0]))
    Rx = axis_angle_to_rotmat(torch.tensor([0.3, 0.0, 0.0]))
    a, b = p6.clone(), p6.clone()
    a[..., 0, :], b[..., 0, :] = rotmat_to_6d(Rx), rotmat_to_6d(R0)
    assert motion_errors(body, a, tr, b, tr, beta)["root_deg"] == pytest.approx(math.degrees(0.3), abs=1e-2)


def test_local_joint_loss_sees_the_joint_angles_only(anny_decimated):
    """The local joint term: 0 for a wrong root alone (where the global term is not), and the
    squared error of the joints posed with the true root (a naive reference) otherwise."""
    from types import SimpleNamespace

    from primocap.train.losses import joint_loss

    body = anny_decimated
    J = len(body.modelled_indices)
    g = torch.Generator().manual_seed(6)
    p6 = rotmat_to_6d(axis_angle_to_rotmat(torch.randn(2, 5, J, 3, generator=g) * 0.3))
    tr = torch.randn(2, 5, 3, generator=g) * 0.1
    beta = torch.randn(2, body.shape_dim, generator=g) * 0.3
    norm = Normalisation(trans_scale=2.0)
    batch = SimpleNamespace(pose6d=p6, trans=tr, beta=beta)
    wrong_root = p6.clone()
    wrong_root[..., 0, :] = rotmat_to_6d(rotation_z(torch.tensor(0.7)) @ sixd_to_rotmat(p6[..., 0, :]))
    dec = SimpleNamespace(pose6d=wrong_root, trans=tr + 0.05)
    assert float(joint_loss(body, dec, batch, norm, local=True)) < 1e-10
    assert float(joint_loss(body, dec, batch, norm)) > 1e-3
    bent = wrong_root.clone()
    bent[..., 3, :] = rotmat_to_6d(axis_angle_to_rotmat(torch.randn(2, 5, 3, generator=g) * 0.5))
    dec = SimpleNamespace(pose6d=bent, trans=tr + 0.05)
    ref_pose = torch.cat([p6[..., :1, :], bent[..., 1:, :]], dim=-2)
    ref = (posed_joints(body, ref_pose, tr * 2.0, beta) - posed_joints(body, p6, tr * 2.0, beta)).pow(2).sum(-1).mean()
    torch.testing.assert_close(joint_loss(body, dec, batch, norm, local=True), ref)
    assert float(ref) > 1e-4


def test_root_weight_adds_the_root_rotation_error():
    """``LossWeights.root``: the root's 6D squared error (a naive reference) enters the total with
    that weight, beside the mean over every joint; 0 leaves the total as it was."""
    from types import SimpleNamespace

    from primocap.train.losses import LossWeights, prior_losses

    g = torch.Generator().manual_seed(7)
    B, n, J, m = 2, 6, 4, 3
    gt6, tr = torch.randn(B, n, J, 6, generator=g), torch.randn(B, n, 3, generator=g)
    dec = SimpleNamespace(
        pose6d=torch.randn(B, n, J, 6, generator=g),
        trans=torch.randn(B, n, 3, generator=g),
        seg_pose6d=torch.randn(B, m, n, J, 6, generator=g),
        seg_trans=torch.randn(B, m, n, 3, generator=g),
        masks=torch.rand(B, m, n, generator=g),
        durations=torch.rand(B, m, generator=g),
    )
    mu, lv = torch.randn(B, m, 5, generator=g), torch.randn(B, m, 5, generator=g)
    off, weighted_off = prior_losses(dec, mu, lv, gt6, tr, LossWeights(), 10)
    on, weighted = prior_losses(dec, mu, lv, gt6, tr, LossWeights(root=5.0), 10)
    ref = sum(float(((dec.pose6d[b, t, 0] - gt6[b, t, 0]) ** 2).mean()) for b in range(B) for t in range(n)) / (B * n)
    assert float(on["rec_root"]) == pytest.approx(ref, rel=1e-5)
    assert float(on["total"] - off["total"]) == pytest.approx(5.0 * ref, rel=1e-4)
    assert "rec_root" in weighted and "rec_root" not in weighted_off


def test_window_sampler_canonical_and_speed(sample_cache, anny_decimated):
    from primocap.data.prepare import MotionCache
    from primocap.train.data import WindowSampler

    cache, body = MotionCache.load(sample_cache), anny_decimated
    mod = body.modelled_indices
    norm = Normalisation(frames=16, canonical_heading=True)
    s = WindowSampler(cache, "train", mod, norm, mirror=True, seed=0)
    b = s.batch(0, 6)

    hs = torch.stack([window_heading(sixd_to_rotmat(b.pose6d[i, :, 0])) for i in range(6)])
    assert float(hs.abs().max()) < 1e-4 and b.heading.shape == (6,)
    # speed: a window played at 2x shows twice as much clip in the same presented duration
    fast = WindowSampler(
        cache,
        "train",
        mod,
        Normalisation(frames=16, window_min_s=1.0, window_max_s=1.0),
        mirror=False,
        seed=0,
        speed=(2.0, 2.0),
    )
    rng = np.random.default_rng(0)
    c = fast.clips[0]
    out = fast.window(rng, clip=c)
    assert float(out[5]) == pytest.approx(min(1.0, float(cache.times[cache.offsets[c + 1] - 1]) / 2), rel=1e-5)


def test_training_step_gradient_shares(sample_cache, anny_decimated):
    from primocap.data.prepare import MotionCache
    from primocap.model.prior import MotionPrior
    from primocap.train.data import WindowSampler
    from primocap.train.losses import LossWeights
    from primocap.train.prior import training_step

    cache, body = MotionCache.load(sample_cache), anny_decimated
    mod = body.modelled_indices
    norm = Normalisation(frames=8, canonical_heading=True)
    torch.manual_seed(0)
    model = MotionPrior(preset("tiny", num_joints=len(mod), shape_dim=body.shape_dim))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    b = WindowSampler(cache, "train", mod, norm, seed=0).batch(0, 2)
    L = training_step(
        model, model, opt, b, body, mod, norm, LossWeights(), 10, 0, torch.Generator(), bf16=False, grad_shares=True
    )
    shares = {k: float(v) for k, v in L.items() if k.startswith("share_")}
    assert set(shares) == {
        "share_rec_pose",
        "share_rec_trans",
        "share_segment",
        "share_kl",
        "share_reg",
        "share_joints",
    }
    assert sum(shares.values()) == pytest.approx(1.0, abs=1e-4) and all(v >= 0 for v in shares.values())
    assert float(L["joints"].detach()) > 0
    L = training_step(
        model, model, opt, b, body, mod, norm, LossWeights(local_joints=1.0), 10, 0, torch.Generator(), bf16=False
    )
    assert float(L["local_joints"].detach()) > 0 and "local_joints" not in training_step(
        model, model, opt, b, body, mod, norm, LossWeights(), 10, 0, torch.Generator(), bf16=False
    )
    # fixed segments: the duration prior is a constant, its share 0 (it used to raise)
    fixed = MotionPrior(preset("tiny", num_joints=len(mod), shape_dim=body.shape_dim, fixed_segments=True))
    opt = torch.optim.AdamW(fixed.parameters(), lr=1e-3)
    L = training_step(
        fixed, fixed, opt, b, body, mod, norm, LossWeights(), 10, 0, torch.Generator(), bf16=False, grad_shares=True
    )
    assert float(L["share_reg"]) == 0.0


def test_evaluate_prior_window_of_the_whole_clip(anny_decimated):
    """A window as long as the clip (to within a frame) is evaluated, not NaN; a longer one is NaN."""
    from primocap.data.motion import Motion
    from primocap.evaluate.prior_eval import evaluate_prior
    from primocap.model.checkpoint import prior_meta
    from primocap.model.prior import MotionPrior

    body = anny_decimated
    mod = body.modelled_indices
    cfg = preset("tiny", num_joints=len(mod), shape_dim=body.shape_dim)
    torch.manual_seed(0)
    model = MotionPrior(cfg).eval()
    n = 120  # 4.0 s at 30 fps: last timestamp 3.967 s
    rot = np.broadcast_to(np.eye(3, dtype=np.float32), (n, body.num_joints, 3, 3)).copy()
    m = Motion(
        timestamps=np.arange(n) / 30.0,
        rotations=rot,
        trans=np.zeros((n, 3), np.float32),
        shape=np.zeros(body.shape_dim, np.float32),
        joint_names=body.joint_names,
        body_id=body.body_id,
    )
    meta = prior_meta(cfg, Normalisation(canonical_heading=True), body, "test", 0)
    res = evaluate_prior(model, meta, [m], body, durations=(4.0, 4.2))
    assert res["windows"] == [1, 0] and np.isfinite(res["mpjpe_mm"][0]) and np.isnan(res["mpjpe_mm"][1])
    assert res["local_mm"][0] <= res["mpjpe_mm"][0] + 1e-3


@pytest.mark.parametrize("canonical", [False, True])
def test_normalisation_height_ref_moves_the_window(canonical):
    """With height_ref, the window's mean root height becomes height_ref and the move is the
    centre's third entry (the round trip still holds); without it heights stay absolute."""
    g = torch.Generator().manual_seed(2)
    n = 30
    root = rotation_z(torch.rand(n, generator=g) + 1.0)
    trans = torch.randn(n, 3, generator=g) * 0.2 + torch.tensor([1.0, 2.0, 1.4])
    for ref in (None, 0.85):
        norm = Normalisation(canonical_heading=canonical, height_ref=ref)
        r2, trn, center, h = norm.window(root, trans)
        torch.testing.assert_close(trn * norm.trans_scale @ rotation_z(h).T + center, trans, atol=1e-5, rtol=0)
        mean_z = float(trn[:, 2].mean() * norm.trans_scale)
        if ref is None:
            assert float(center[2]) == 0.0 and mean_z == pytest.approx(float(trans[:, 2].mean()), abs=1e-5)
        else:
            assert mean_z == pytest.approx(ref, abs=1e-5)
            assert float(center[2]) == pytest.approx(float(trans[:, 2].mean()) - ref, abs=1e-5)
        # heights within the window keep their differences
        torch.testing.assert_close(
            (trn[:, 2] - trn[0, 2]) * norm.trans_scale, trans[:, 2] - trans[0, 2], atol=1e-5, rtol=0
        )


def test_upper_body_joints_and_mixing(sample_cache, anny_decimated):
    from primocap.data.prepare import MotionCache
    from primocap.errors import PrimocapError
    from primocap.train.data import WindowSampler, upper_body_joints

    cache, body = MotionCache.load(sample_cache), anny_decimated
    up = upper_body_joints(body.joint_names, body.parents)
    names = {body.joint_names[i] for i in up}
    assert {"Spine", "Head", "LeftHand", "RightArm"} <= names
    assert not names & {"Hips", "LowerBack", "LeftUpLeg", "RightFoot"}
    with pytest.raises(PrimocapError, match="spine"):
        upper_body_joints(["root", "leg", "arm"], [-1, 0, 0])
    mod = body.modelled_indices
    norm = Normalisation(frames=16, canonical_heading=True)
    with pytest.raises(PrimocapError, match="upper"):
        WindowSampler(cache, "train", mod, norm, seed=0, mix_upper=0.5)
    plain = WindowSampler(cache, "train", mod, norm, seed=0).batch(2, 6)
    mixed = WindowSampler(cache, "train", mod, norm, seed=0, mix_upper=1.0, upper=up).batch(2, 6)
    um = [mod.index(j) for j in up if j in mod]
    lm = [i for i in range(len(mod)) if i not in um]
    # the lower body, root and trajectory stay; every window's upper body changes ...
    assert torch.equal(plain.pose6d[:, :, lm], mixed.pose6d[:, :, lm])
    assert torch.equal(plain.trans, mixed.trans) and torch.equal(plain.t, mixed.t)
    assert all(not torch.equal(plain.pose6d[i][:, um], mixed.pose6d[i][:, um]) for i in range(6))
    # ... to the upper body of another window, frame for frame
    for i in range(6):
        for k in range(16):
            row = mixed.pose6d[i, k, um]
            hits = [d for d in range(6) if d != i and (plain.pose6d[d][:, um] == row).all(-1).all(-1).any()]
            assert hits, (i, k)


def test_limb_parts_of_a_tree():
    from primocap.train.data import limb_parts

    # root 0 with two legs (1-2, 3) and a spine 4 -> chest 5 with two arms (6, 7-8) and a head 9
    parents = [-1, 0, 1, 0, 0, 4, 5, 5, 7, 5]
    assert limb_parts(parents) == [[0, 4, 5], [1, 2], [3], [6], [7, 8], [9]]
    assert limb_parts([-1, 0, 1]) == [[0, 1, 2]]  # a chain has no limbs


def test_limb_mixing_takes_each_limb_from_another_window(sample_cache, anny_decimated):
    from primocap.data.prepare import MotionCache
    from primocap.errors import PrimocapError
    from primocap.train.data import WindowSampler, limb_parts

    cache, body = MotionCache.load(sample_cache), anny_decimated
    mod = list(body.modelled_indices)
    parts = [[mod.index(j) for j in p if j in mod] for p in limb_parts(body.parents)]
    assert {body.joint_names[mod[j]] for j in parts[0]} == {"Hips", "LowerBack", "Spine", "Spine1"}
    assert len(parts) == 6 and sorted(j for p in parts for j in p) == list(range(len(mod)))
    norm = Normalisation(frames=16, canonical_heading=True)
    with pytest.raises(PrimocapError, match="parents"):
        WindowSampler(cache, "train", mod, norm, seed=0, mix_limbs=0.5)
    plain = WindowSampler(cache, "train", mod, norm, seed=0).batch(2, 8)
    mixed = WindowSampler(cache, "train", mod, norm, seed=0, mix_limbs=1.0, parents=body.parents).batch(2, 8)
    # the trunk, root and trajectory stay
    assert torch.equal(plain.pose6d[:, :, parts[0]], mixed.pose6d[:, :, parts[0]])
    assert torch.equal(plain.trans, mixed.trans) and torch.equal(plain.t, mixed.t)
    changed = 0
    for i in range(8):
        for limb in parts[1:]:
            if torch.equal(plain.pose6d[i][:, limb], mixed.pose6d[i][:, limb]):
                continue
            changed += 1
            for k in range(16):  # a changed limb is another window's, frame for frame
                row = mixed.pose6d[i, k, limb]
                assert any(d != i and (plain.pose6d[d][:, limb] == row).all(-1).all(-1).any() for d in range(8))
    assert 10 <= changed <= 30  # about half of the 40 limbs


def test_joint_jitter_turns_each_joint_by_one_constant_rotation(sample_cache, anny_decimated):
    from primocap.data.prepare import MotionCache
    from primocap.geometry.rotations import rotation_angle, sixd_to_rotmat
    from primocap.train.data import WindowSampler

    cache, mod = MotionCache.load(sample_cache), anny_decimated.modelled_indices
    norm = Normalisation(frames=16, canonical_heading=True)
    plain = WindowSampler(cache, "train", mod, norm, mirror=False, seed=4).batch(1, 4)
    jit = WindowSampler(cache, "train", mod, norm, mirror=False, seed=4, jitter_deg=10.0).batch(1, 4)
    # the root, trajectory and timestamps stay (the yaw drawn after the offsets is removed again)
    torch.testing.assert_close(jit.pose6d[:, :, 0], plain.pose6d[:, :, 0], atol=1e-5, rtol=0)
    torch.testing.assert_close(jit.trans, plain.trans, atol=1e-5, rtol=0)
    assert torch.equal(jit.t, plain.t)
    Rp, Rj = sixd_to_rotmat(plain.pose6d[:, :, 1:]), sixd_to_rotmat(jit.pose6d[:, :, 1:])
    off = Rp.transpose(-1, -2) @ Rj  # (B, n, J-1, 3, 3): the offset, in the joint's frame
    torch.testing.assert_close(off, off[:, :1].expand_as(off), atol=1e-4, rtol=0)  # constant in time
    deg = torch.rad2deg(rotation_angle(Rp[:, 0], Rj[:, 0]))  # (B, J-1)
    assert (deg.amax(-1) > 0.5).all() and deg.max() < 60.0  # every window turned, none wildly
    assert deg.std(-1).gt(0).all()  # one offset per joint, not one for all


def test_clip_groups_and_balanced_weights():
    from primocap.train.data import clip_group, clip_weights

    clips = [
        {"name": "dataset-2_walk_normal_001.bvh", "frames": 300},
        {"name": "dataset-2_walk_happy_002.bvh", "frames": 500},
        {"name": "dataset-1_kick_proud_001.bvh", "frames": 100},
        {"name": "01_03.bvh", "source": "cmu/subject01/01_03.bvh", "frames": 100},
    ]
    assert [clip_group(c) for c in clips] == ["dataset-2_walk", "dataset-2_walk", "dataset-1_kick", "cmu/subject01"]
    np.testing.assert_allclose(clip_weights(clips), [0.3, 0.5, 0.1, 0.1])  # by frames, as before
    share = lambda p: [p[0] + p[1], p[2], p[3]]  # noqa: E731
    np.testing.assert_allclose(share(clip_weights(clips, 1.0)), [1 / 3] * 3)  # every group as often
    np.testing.assert_allclose(clip_weights(clips, 1.0)[:2] / clip_weights(clips, 1.0)[:2].sum(), [0.375, 0.625])
    half = np.array(share(clip_weights(clips, 0.5)))
    np.testing.assert_allclose(half / half.sum(), np.sqrt([800, 100, 100]) / np.sqrt([800, 100, 100]).sum())


def _random_motion(body, n: int, seed: int, scale: float = 0.3, step=(0.01, 0.005, 0.0)):
    """A 30 fps motion of ``n`` frames: joint rotations of random axis-angles (``scale`` rad),
    the root 0.9 m up moving by ``step`` metres a frame."""
    from primocap.data.motion import Motion

    g = torch.Generator().manual_seed(seed)
    rot = axis_angle_to_rotmat(torch.randn(n, body.num_joints, 3, generator=g) * scale).numpy()
    trans = np.cumsum(np.full((n, 3), step, np.float32), 0) + np.float32([0, 0, 0.9])
    return Motion(
        timestamps=np.arange(n) / 30.0,
        rotations=rot,
        trans=trans.astype(np.float32),
        shape=np.zeros(body.shape_dim, np.float32),
        joint_names=body.joint_names,
        body_id=body.body_id,
    )


def test_evaluate_prior_with_height_ref_ignores_the_root_height(anny_decimated):
    """Under height_ref a motion lifted by 0.6 m is auto-encoded exactly as the original (the
    move is outside the code); with absolute heights the lift changes the result."""
    from dataclasses import replace

    from primocap.evaluate.prior_eval import evaluate_prior
    from primocap.model.checkpoint import prior_meta
    from primocap.model.prior import MotionPrior

    body = anny_decimated
    cfg = preset("tiny", num_joints=len(body.modelled_indices), shape_dim=body.shape_dim)
    torch.manual_seed(0)
    model = MotionPrior(cfg).eval()
    m = _random_motion(body, 60, seed=3, scale=0.2, step=(0.01, 0.0, 0.0))
    lifted = replace(m, trans=(m.trans + np.float32([0, 0, 0.6])).astype(np.float32))
    for ref, same in ((0.85, True), (None, False)):
        meta = prior_meta(cfg, Normalisation(canonical_heading=True, height_ref=ref), body, "test", 0)
        a, b = (evaluate_prior(model, meta, [x], body, durations=(1.5,)) for x in (m, lifted))
        assert (abs(a["mpjpe_mm"][0] - b["mpjpe_mm"][0]) < 1e-3) == same, (ref, a["mpjpe_mm"], b["mpjpe_mm"])


def test_fitted_codes_decode_nearer_the_motion(anny_decimated):
    """fit_codes: 0 steps are the encoder's means; steps lower the fitting loss (against a
    naive reference of it) and move neither the model's weights nor their gradients; evaluate
    with fit steps is nearer the motion than the auto-encoding; negative steps are refused."""
    from primocap.errors import PrimocapError
    from primocap.evaluate.prior_eval import evaluate_prior, window_batch
    from primocap.model.checkpoint import prior_meta
    from primocap.model.fit import code_fit_loss, fit_codes
    from primocap.model.prior import MotionPrior

    body = anny_decimated
    cfg = preset("tiny", num_joints=len(body.modelled_indices), shape_dim=body.shape_dim)
    torch.manual_seed(0)
    model = MotionPrior(cfg).eval()
    norm = Normalisation(canonical_heading=True, height_ref=0.85)
    m = _random_motion(body, 45, seed=4)
    p6, tr, t, beta, _ = window_batch(m, 0.0, 1.5, body.modelled_indices, norm)
    s = norm.trans_scale
    with torch.no_grad():  # as fit_codes reads it (a transformer without gradients takes its fast path)
        mu = model.encoder(p6, tr, t)[0]
    assert torch.equal(fit_codes(model, body, p6, tr, t, beta, s, 0), mu)
    # a motion the decoder can hold exactly (codes beside the encoder's): the fit gets near it
    with torch.no_grad():
        held = model.decoder(mu + 0.5 * torch.randn(mu.shape, generator=torch.Generator().manual_seed(5)), beta, t)
    p6, tr = held.pose6d, held.trans
    with torch.no_grad():
        mu = model.encoder(p6, tr, t)[0]
    before = [p.detach().clone() for p in model.parameters()]
    z = fit_codes(model, body, p6, tr, t, beta, s, 60, lr=0.05)
    assert all(torch.equal(a, p) for a, p in zip(before, model.parameters()))
    assert all(p.grad is None for p in model.parameters()) and not z.requires_grad
    target = posed_joints(body, p6, tr * s, beta)

    def naive(z):  # the loss written out: global joints, then with the true root put back
        with torch.no_grad():
            dec = model.decoder(z, beta, t)
            g = posed_joints(body, dec.pose6d, dec.trans * s, beta)
            lp6 = torch.cat([p6[..., :1, :], dec.pose6d[..., 1:, :]], dim=-2)
            lo = posed_joints(body, lp6, tr * s, beta)
            return float(((g - target) ** 2).sum(-1).mean() + ((lo - target) ** 2).sum(-1).mean())

    with torch.no_grad():
        got = float(code_fit_loss(body, model.decoder(mu, beta, t), p6, tr, beta, s, target))
    assert got == pytest.approx(naive(mu), rel=1e-5)
    assert naive(z) < 0.3 * naive(mu), (naive(z), naive(mu))
    meta = prior_meta(cfg, norm, body, "test", 0)
    plain, fitted = (evaluate_prior(model, meta, [m], body, durations=(1.5,), fit_steps=k) for k in (0, 20))
    assert fitted["mpjpe_mm"][0] < plain["mpjpe_mm"][0], (fitted, plain)
    with pytest.raises(PrimocapError, match="fit steps"):
        fit_codes(model, body, p6, tr, t, beta, s, -1)

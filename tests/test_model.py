"""The motion prior (parametric encoder, implicit decoder), the KL terms and the point-cloud encoder."""

from __future__ import annotations

import math

import pytest
import torch

from primocap.errors import PrimocapError
from primocap.geometry.rotations import rotmat_to_6d
from primocap.model.config import PRESETS, PriorConfig, preset
from primocap.model.pointnet import (
    PointCloudEncoder,
    PointEncoderConfig,
    cloud_centre,
    heading_pair,
    heading_targets,
    mean_heading_outputs,
    subsample_points,
)
from primocap.model.prior import ImplicitDecoder, MotionPrior, kl_gaussians, kl_standard_normal

J, S = 21, 6


def _cfg(**kw) -> PriorConfig:
    return preset("tiny", **{"num_joints": J, "shape_dim": S, **kw})


def _inputs(B: int, n: int, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    R = torch.linalg.qr(torch.randn(B, n, J, 3, 3, generator=g, dtype=dtype))[0]
    pose6d = rotmat_to_6d(R)
    trans = torch.randn(B, n, 3, generator=g, dtype=dtype) * 0.3
    t = torch.sort(torch.rand(B, n, generator=g, dtype=dtype), dim=-1).values
    beta = torch.randn(B, S, generator=g, dtype=dtype) * 0.5
    return pose6d, trans, t, beta


@pytest.fixture(scope="module")
def prior() -> MotionPrior:
    torch.manual_seed(0)
    return MotionPrior(_cfg()).eval()


def _z(B: int, cfg: PriorConfig, seed: int = 1, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, cfg.num_primitives, cfg.latent_dim, generator=g, dtype=dtype)


# -- config ----------------------------------------------------------------------------------


def test_presets_and_unknown_preset():
    for name in PRESETS:
        cfg = preset(name, num_joints=J, shape_dim=S)
        assert cfg.frame_dim == J * 6 + 3
        assert cfg.d_model % cfg.num_heads == 0
    with pytest.raises(PrimocapError):
        preset("huge")


# -- shapes ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 7, 50])
def test_encoder_decoder_shapes(prior, n):
    cfg = prior.cfg
    B = 2
    pose6d, trans, t, beta = _inputs(B, n)
    with torch.no_grad():
        mu, logvar = prior.encoder(pose6d, trans, t)
        assert mu.shape == logvar.shape == (B, cfg.num_primitives, cfg.latent_dim)
        assert torch.isfinite(mu).all() and torch.isfinite(logvar).all()
        dec = prior.decoder(mu, beta, t)
    m = cfg.num_primitives
    assert dec.pose6d.shape == (B, n, J, 6)
    assert dec.rotations.shape == (B, n, J, 3, 3)
    assert dec.trans.shape == (B, n, 3)
    assert dec.seg_pose6d.shape == (B, m, n, J, 6)
    assert dec.seg_trans.shape == (B, m, n, 3)
    assert dec.masks.shape == (B, m, n)
    assert dec.durations.shape == dec.starts.shape == (B, m)


def test_forward_decodes_at_other_timestamps(prior):
    pose6d, trans, t, beta = _inputs(2, 7)
    t_out = torch.linspace(0, 1, 13).expand(2, 13)
    with torch.no_grad():
        dec, mu, logvar = prior(pose6d, trans, t, beta, t_out=t_out, sample=False)
        dec_mu = prior.decoder(mu, beta, t_out)
    assert dec.pose6d.shape == (2, 13, J, 6)
    torch.testing.assert_close(dec.pose6d, dec_mu.pose6d)


def test_sample_reparametrisation():
    mu = torch.randn(3, 4, 8)
    logvar = torch.full((3, 4, 8), -200.0)  # sigma ~ 0
    torch.testing.assert_close(MotionPrior.sample(mu, logvar), mu)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    lv = torch.zeros(3, 4, 8)
    torch.testing.assert_close(MotionPrior.sample(mu, lv, g1), MotionPrior.sample(mu, lv, g2))


def test_padding_mask_invariance(prior):
    B, n, extra = 2, 7, 5
    pose6d, trans, t, beta = _inputs(B, n)
    p2, tr2, t2, _ = _inputs(B, extra, seed=3)
    with torch.no_grad():
        mu, lv = prior.encoder(pose6d, trans, t, torch.ones(B, n, dtype=torch.bool))
        mu0, lv0 = prior.encoder(pose6d, trans, t)  # mask None == all valid
        mask = torch.cat([torch.ones(B, n, dtype=torch.bool), torch.zeros(B, extra, dtype=torch.bool)], 1)
        mu_p, lv_p = prior.encoder(
            torch.cat([pose6d, p2 * 10], 1), torch.cat([trans, tr2 * 10], 1), torch.cat([t, t2], 1), mask
        )
    torch.testing.assert_close(mu, mu0, atol=1e-6, rtol=0)
    torch.testing.assert_close(mu_p, mu, atol=1e-5, rtol=0)
    torch.testing.assert_close(lv_p, lv, atol=1e-5, rtol=0)


def test_ragged_batch_matches_single(prior):
    """A short sequence padded inside a batch encodes as it does alone."""
    pose6d, trans, t, beta = _inputs(2, 9)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 4:] = False
    with torch.no_grad():
        mu_b, _ = prior.encoder(pose6d, trans, t, mask)
        mu_1, _ = prior.encoder(pose6d[1:, :4], trans[1:, :4], t[1:, :4])
    torch.testing.assert_close(mu_b[1:], mu_1, atol=1e-5, rtol=0)


# -- decoder ---------------------------------------------------------------------------------


def test_decoder_arbitrary_and_independent_timestamps(prior):
    cfg = prior.cfg
    z = _z(2, cfg)
    beta = torch.randn(2, S)
    a, b = 0.123, 0.871
    with torch.no_grad():
        both = prior.decoder(z, beta, torch.tensor([[a, b], [a, b]]))
        only_a = prior.decoder(z, beta, torch.tensor([[a], [a]]))
        only_b = prior.decoder(z, beta, torch.tensor([[b], [b]]))
        # outside [0, 1] too (extrapolation is defined)
        out = prior.decoder(z, beta, torch.tensor([[-0.2, 1.3], [0.5, 2.0]]))
    torch.testing.assert_close(both.pose6d[:, :1], only_a.pose6d, atol=1e-6, rtol=0)
    torch.testing.assert_close(both.pose6d[:, 1:], only_b.pose6d, atol=1e-6, rtol=0)
    torch.testing.assert_close(both.trans[:, :1], only_a.trans, atol=1e-6, rtol=0)
    torch.testing.assert_close(both.trans[:, 1:], only_b.trans, atol=1e-6, rtol=0)
    assert torch.isfinite(out.pose6d).all() and torch.isfinite(out.trans).all()


def test_decoder_batch_independent(prior):
    cfg = prior.cfg
    z = _z(3, cfg)
    beta = torch.randn(3, S)
    t = torch.rand(3, 6)
    with torch.no_grad():
        full = prior.decoder(z, beta, t)
        one = prior.decoder(z[1:2], beta[1:2], t[1:2])
    torch.testing.assert_close(full.pose6d[1:2], one.pose6d, atol=1e-6, rtol=0)


def test_fixed_shape_decodes_every_beta_as_the_training_shape():
    """With ``fixed_shape`` set, the decoder's output does not depend on beta (no gradient
    reaches it) and is its output for the fixed shape; unset, beta matters."""
    torch.manual_seed(0)
    m = MotionPrior(_cfg()).eval()
    z, t = _z(2, m.cfg), torch.rand(2, 7)
    beta = torch.randn(2, S, requires_grad=True)
    shape = torch.randn(S)
    with torch.no_grad():
        free = m.decoder(z, beta, t)
        ref = m.decoder(z, shape.expand(2, -1), t)
    assert not torch.allclose(free.pose6d, ref.pose6d)
    m.decoder.fixed_shape = shape
    fixed = m.decoder(z, beta, t)
    torch.testing.assert_close(fixed.pose6d, ref.pose6d)
    torch.testing.assert_close(fixed.trans, ref.trans)
    assert not fixed.trans.requires_grad or torch.autograd.grad(fixed.trans.sum(), beta, allow_unused=True)[0] is None


def test_blending_weights_formula(prior):
    dec_mod = prior.decoder
    cfg = prior.cfg
    m = cfg.num_primitives
    z = _z(2, cfg, seed=4) * 3
    beta = torch.randn(2, S)
    t = torch.linspace(-0.1, 1.1, 25).expand(2, 25)
    with torch.no_grad():
        d, tau, R, offs = dec_mod.segments(z, beta)
        dec = dec_mod(z, beta, t)
    # starts are the cumulative sum of the previous durations
    torch.testing.assert_close(tau[:, 0], torch.zeros(2))
    torch.testing.assert_close(tau[:, 1:], torch.cumsum(d, -1)[:, :-1], atol=1e-6, rtol=0)
    assert (d > 0).all()
    torch.testing.assert_close(dec.durations, d)
    torch.testing.assert_close(dec.starts, tau)
    # yaw-only segment rotations
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(2, m, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(R[..., 2, :], torch.tensor([0.0, 0.0, 1.0]).expand(2, m, 3))
    # naive Gaussian masks
    G = torch.empty(2, m, 25)
    for bi in range(2):
        for i in range(m):
            for k in range(25):
                half = float(d[bi, i]) / 2
                c = float(tau[bi, i]) + half
                G[bi, i, k] = math.exp(-(((float(t[bi, k]) - c) / half) ** 2))
    torch.testing.assert_close(dec.masks, G, atol=1e-5, rtol=1e-4)
    # the blend is the mask-normalised sum of the segments
    w = G / G.sum(1, keepdim=True)
    torch.testing.assert_close(dec.pose6d, (w[..., None, None] * dec.seg_pose6d).sum(1), atol=1e-5, rtol=0)
    torch.testing.assert_close(dec.trans, (w[..., None] * dec.seg_trans).sum(1), atol=1e-5, rtol=0)


def test_top_k_blend_decodes_the_k_largest_masks_at_each_frame():
    """blend_top_k: per frame, the k primitives of largest mask, blended by their renormalised
    masks (a naive reference built from the full decoder's segments)."""
    torch.manual_seed(0)
    cfg = _cfg(num_primitives=6)
    full_mod = ImplicitDecoder(cfg)
    top_mod = ImplicitDecoder(_cfg(num_primitives=6, blend_top_k=2))
    top_mod.load_state_dict(full_mod.state_dict())
    z, beta = _z(2, cfg, seed=3) * 3, torch.randn(2, S)
    t = torch.linspace(-0.1, 1.1, 17).expand(2, 17)
    with torch.no_grad():
        full, top = full_mod(z, beta, t), top_mod(z, beta, t)
    assert top.seg_pose6d.shape == (2, 2, 17, J, 6) and top.masks.shape == (2, 2, 17)
    for b in range(2):
        for f in range(17):
            keep = full.masks[b, :, f].argsort(descending=True)[:2]
            torch.testing.assert_close(top.masks[b, :, f], full.masks[b, keep, f], atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(top.seg_pose6d[b, :, f], full.seg_pose6d[b, keep, f], atol=1e-5, rtol=1e-5)
            w = full.masks[b, keep, f] / full.masks[b, keep, f].sum()
            ref = (w[:, None, None] * full.seg_pose6d[b, keep, f]).sum(0)
            torch.testing.assert_close(top.pose6d[b, f], ref, atol=1e-5, rtol=1e-5)
            ref_t = (w[:, None] * full.seg_trans[b, keep, f]).sum(0)
            torch.testing.assert_close(top.trans[b, f], ref_t, atol=1e-5, rtol=1e-5)
    # k >= m is the full decoder
    same = ImplicitDecoder(_cfg(num_primitives=6, blend_top_k=6))
    same.load_state_dict(full_mod.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(same(z, beta, t).pose6d, full.pose6d)


def test_top_4_blend_is_the_full_blend_with_default_segments():
    """The claim in PriorConfig.blend_top_k: with segments of the default length, the primitives
    beyond the 4 of largest mask weigh less than 1e-6 at any frame, so top-4 decodes as all m."""
    m = 16
    d = torch.full((m,), 1.0 / m)
    centre = (torch.arange(m) + 0.5) / m
    t = torch.linspace(0, 1, 2001)
    logits = -(((t[None] - centre[:, None]) / (d[:, None] / 2)) ** 2)
    w = torch.softmax(logits.double(), 0)
    dropped = w.sort(0, descending=True).values[4:].sum(0)
    assert float(dropped.max()) < 1e-6
    torch.manual_seed(0)
    cfg = _cfg(num_primitives=m)
    full_mod, top_mod = ImplicitDecoder(cfg), ImplicitDecoder(_cfg(num_primitives=m, blend_top_k=4))
    top_mod.load_state_dict(full_mod.state_dict())
    z = torch.zeros(2, m, cfg.latent_dim)  # the initial durations: near 1/m
    beta, tt = torch.randn(2, S), torch.rand(2, 40)
    with torch.no_grad():
        torch.testing.assert_close(top_mod(z, beta, tt).pose6d, full_mod(z, beta, tt).pose6d, atol=1e-5, rtol=0)


def test_top_k_blend_gradcheck():
    torch.manual_seed(0)
    cfg = _cfg(num_primitives=5, blend_top_k=3, dropout=0.0)
    dec_mod = ImplicitDecoder(cfg).double()
    z = (_z(1, cfg, seed=2, dtype=torch.float64) * 2).requires_grad_()
    beta = torch.randn(1, S, dtype=torch.float64)
    t = torch.tensor([[0.05, 0.31, 0.52, 0.77, 0.93]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda z: dec_mod(z, beta, t).pose6d, (z,), eps=1e-6, atol=1e-5)


def test_fixed_segments():
    torch.manual_seed(0)
    cfg = _cfg(fixed_segments=True)
    dec_mod = ImplicitDecoder(cfg)
    m = cfg.num_primitives
    z = _z(2, cfg) * 5
    with torch.no_grad():
        d, tau, _, _ = dec_mod.segments(z, torch.randn(2, S))
    torch.testing.assert_close(d, torch.full((2, m), 1.0 / m))
    torch.testing.assert_close(tau, (torch.arange(m) / m).expand(2, m), atol=1e-6, rtol=0)


def test_initial_durations_near_uniform():
    torch.manual_seed(0)
    cfg = _cfg()
    dec_mod = ImplicitDecoder(cfg)
    m = cfg.num_primitives
    with torch.no_grad():
        d, _, R, _ = dec_mod.segments(torch.zeros(1, m, cfg.latent_dim), torch.zeros(1, S))
    assert ((d - 1.0 / m).abs() < 0.1 / m).all(), d
    torch.testing.assert_close(R, torch.eye(3).expand(1, m, 3, 3), atol=0.1, rtol=0)


def test_rotation_output_orthonormal(prior):
    z = _z(2, prior.cfg) * 2
    with torch.no_grad():
        dec = prior.decoder(z, torch.randn(2, S), torch.rand(2, 11))
    R = dec.rotations
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2]), atol=1e-5, rtol=0)


def test_single_primitive_blend_is_the_segment():
    torch.manual_seed(0)
    cfg = _cfg(num_primitives=1)
    model = MotionPrior(cfg).eval()
    z = _z(2, cfg)
    with torch.no_grad():
        dec = model.decoder(z, torch.randn(2, S), torch.linspace(-0.5, 1.5, 9).expand(2, 9))
    torch.testing.assert_close(dec.pose6d, dec.seg_pose6d[:, 0])
    torch.testing.assert_close(dec.trans, dec.seg_trans[:, 0])


@pytest.mark.parametrize("small", [True, False], ids=["micro", "tiny"])
def test_decoder_gradcheck_float64(small):
    torch.manual_seed(0)
    if small:
        cfg = _cfg(
            num_primitives=2,
            latent_dim=3,
            primitive_hidden=8,
            segment_hidden=8,
            time_frequencies=2,
            num_joints=2,
            shape_dim=2,
        )
    else:
        cfg = _cfg()
    dec_mod = MotionPrior(cfg).double().decoder
    beta = torch.randn(1, cfg.shape_dim, dtype=torch.float64)
    t = torch.tensor([[0.1, 0.45, 0.9]], dtype=torch.float64)
    z = torch.randn(1, cfg.num_primitives, cfg.latent_dim, dtype=torch.float64, requires_grad=True)

    def f(z):
        out = dec_mod(z, beta, t)
        return out.pose6d, out.trans, out.rotations

    assert torch.autograd.gradcheck(f, (z,), eps=1e-6, atol=1e-5)


def test_gradients_reach_all_parameters(prior):
    model = MotionPrior(prior.cfg).train()
    pose6d, trans, t, beta = _inputs(2, 7)
    dec, mu, logvar = model(pose6d, trans, t, beta)
    loss = dec.pose6d.pow(2).mean() + dec.trans.pow(2).mean() + kl_standard_normal(mu, logvar)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing


# -- KL --------------------------------------------------------------------------------------


def test_kl_standard_normal():
    assert float(kl_standard_normal(torch.zeros(2, 4, 8), torch.zeros(2, 4, 8))) == 0.0
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(2, 4, 8, generator=g, dtype=torch.float64)
    lv = torch.randn(2, 4, 8, generator=g, dtype=torch.float64)
    kl = float(kl_standard_normal(mu, lv))
    assert kl > 0
    # naive: per (b, i), sum over D of 0.5 (mu^2 + sigma^2 - 1 - log sigma^2), then the mean
    tot = 0.0
    for b in range(2):
        for i in range(4):
            tot += sum(0.5 * (mu[b, i, k] ** 2 + math.exp(lv[b, i, k]) - 1 - lv[b, i, k]) for k in range(8))
    assert kl == pytest.approx(float(tot) / 8, rel=1e-10)


def test_kl_gaussians():
    g = torch.Generator().manual_seed(1)
    mp = torch.randn(2, 3, 5, generator=g, dtype=torch.float64)
    lp = torch.randn(2, 3, 5, generator=g, dtype=torch.float64)
    mq = torch.randn(2, 3, 5, generator=g, dtype=torch.float64)
    lq = torch.randn(2, 3, 5, generator=g, dtype=torch.float64)
    assert abs(float(kl_gaussians(mp, lp, mp, lp))) < 1e-12
    kl = float(kl_gaussians(mp, lp, mq, lq))
    assert kl > 0
    sp, sq = (0.5 * lp).exp(), (0.5 * lq).exp()
    naive = (torch.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5).sum(-1).mean()
    assert kl == pytest.approx(float(naive), rel=1e-10)
    # against the standard normal
    torch.testing.assert_close(
        kl_gaussians(mp, lp, torch.zeros_like(mp), torch.zeros_like(lp)), kl_standard_normal(mp, lp)
    )
    # against torch.distributions
    ref = (
        torch.distributions.kl_divergence(torch.distributions.Normal(mp, sp), torch.distributions.Normal(mq, sq))
        .sum(-1)
        .mean()
    )
    assert kl == pytest.approx(float(ref), rel=1e-10)


# -- point-cloud encoder ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def pc_encoder() -> PointCloudEncoder:
    torch.manual_seed(0)
    return PointCloudEncoder(_cfg(), PointEncoderConfig(widths=(16, 32))).eval()


def _clouds(B, n, P, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(B, n, P, 3, generator=g) * 0.3
    t = torch.sort(torch.rand(B, n, generator=g), -1).values
    return pts, torch.ones(B, n, P, dtype=torch.bool), t


def test_pointcloud_encoder_shapes(pc_encoder):
    cfg = pc_encoder.cfg
    pts, mask, t = _clouds(2, 5, 40)
    with torch.no_grad():
        mu, lv = pc_encoder(pts, mask, t)
    assert mu.shape == lv.shape == (2, cfg.num_primitives, cfg.latent_dim)


def test_pointcloud_encoder_permutation_invariance(pc_encoder):
    pts, mask, t = _clouds(2, 5, 40)
    g = torch.Generator().manual_seed(1)
    perm = torch.stack([torch.stack([torch.randperm(40, generator=g) for _ in range(5)]) for _ in range(2)])
    shuffled = torch.gather(pts, 2, perm[..., None].expand(-1, -1, -1, 3))
    with torch.no_grad():
        mu, lv = pc_encoder(pts, mask, t)
        mu2, lv2 = pc_encoder(shuffled, mask, t)
    torch.testing.assert_close(mu2, mu, atol=1e-5, rtol=0)
    torch.testing.assert_close(lv2, lv, atol=1e-5, rtol=0)


def test_pointcloud_encoder_padded_points(pc_encoder):
    pts, mask, t = _clouds(2, 5, 30)
    junk = torch.randn(2, 5, 12, 3) * 50
    pmask = torch.cat([mask, torch.zeros(2, 5, 12, dtype=torch.bool)], 2)
    with torch.no_grad():
        mu, _ = pc_encoder(pts, mask, t)
        mu2, _ = pc_encoder(torch.cat([pts, junk], 2), pmask, t)
    torch.testing.assert_close(mu2, mu, atol=1e-5, rtol=0)


def test_pointcloud_encoder_padded_frames(pc_encoder):
    pts, mask, t = _clouds(1, 5, 30)
    extra, emask, et = _clouds(1, 3, 30, seed=2)
    fmask = torch.tensor([[True] * 5 + [False] * 3])
    with torch.no_grad():
        mu, _ = pc_encoder(pts, mask, t)
        mu2, _ = pc_encoder(torch.cat([pts, extra], 1), torch.cat([mask, emask], 1), torch.cat([t, et], 1), fmask)
    torch.testing.assert_close(mu2, mu, atol=1e-5, rtol=0)


def test_pointcloud_encoder_empty_frames_finite(pc_encoder):
    pts, mask, t = _clouds(2, 5, 20)
    mask[0, 2] = False  # a frame with no points
    mask[1] = False  # a sequence with no points at all
    with torch.no_grad():
        mu, lv = pc_encoder(pts, mask, t)
        feats = pc_encoder.pointnet(pts, mask)
    assert torch.isfinite(mu).all() and torch.isfinite(lv).all()
    assert (feats[0, 2] == 0).all() and (feats[1] == 0).all()


def test_pointcloud_encoder_gradients_with_empty_frame(pc_encoder):
    enc = PointCloudEncoder(pc_encoder.cfg, pc_encoder.pcfg).train()
    pts, mask, t = _clouds(1, 4, 10)
    mask[0, 1] = False
    mu, lv = enc(pts, mask, t)
    (mu.sum() + lv.sum()).backward()
    for n, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), n


# -- heading-reading point-cloud encoder --------------------------------------------------------


def _wrap(a):
    return torch.atan2(torch.sin(a), torch.cos(a))


def test_heading_pair_reads_targets_back():
    h = torch.linspace(-3.1, 3.1, 13, dtype=torch.float64)
    pair = heading_pair(heading_targets(h))
    torch.testing.assert_close(_wrap(pair[:, 0] - h), torch.zeros_like(h), atol=1e-9, rtol=0)
    torch.testing.assert_close(_wrap(pair[:, 1] - pair[:, 0]).abs(), torch.full_like(h, math.pi), atol=1e-9, rtol=0)


def test_heading_pair_takes_the_axis_side_nearer_the_direction():
    # the axis (2h) says 30 degrees; a direction pointing backwards (200 degrees) flips it
    axis = torch.tensor(math.radians(30.0))
    for direction, expect in ((math.radians(10.0), 30.0), (math.radians(200.0), 210.0)):
        out = torch.stack(
            [
                torch.tensor(math.cos(direction)),
                torch.tensor(math.sin(direction)),
                torch.cos(2 * axis),
                torch.sin(2 * axis),
            ]
        )[None]
        got = math.degrees(float(heading_pair(out)[0, 0])) % 360
        assert got == pytest.approx(expect, abs=1e-4)


def test_subsample_points_keeps_valid_points_first():
    pts, mask, _ = _clouds(1, 2, 10)
    mask[0, 0, 3:] = False  # 3 valid points in frame 0
    sub, smask = subsample_points(pts, mask, 5, torch.Generator().manual_seed(0))
    assert sub.shape == (1, 2, 5, 3) and smask.shape == (1, 2, 5)
    assert smask[0, 0].tolist() == [True] * 3 + [False] * 2 and smask[0, 1].all()
    kept = {tuple(p.tolist()) for p in sub[0, 0, :3]}
    assert kept == {tuple(p.tolist()) for p in pts[0, 0, :3]}
    same, smask2 = subsample_points(pts, mask, 10)
    assert same is pts and smask2 is mask


@pytest.fixture(scope="module")
def heading_encoder() -> PointCloudEncoder:
    torch.manual_seed(0)
    return PointCloudEncoder(_cfg(), PointEncoderConfig(widths=(16, 32), heading=True, heading_points=8)).eval()


@pytest.mark.parametrize("readings", [2, 4])
def test_hypotheses_are_the_codes_of_the_turned_clouds(heading_encoder, readings):
    """Naive reference: each reading is the encoder run on the clouds turned to its heading; with
    4 readings the first two are the front/back pair and the others the quarter turns."""
    enc = heading_encoder
    pts, mask, t = _clouds(2, 4, 20)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        h, mu, lv, c = enc.hypotheses(pts, mask, t, gen=g, readings=readings)
        sub, smask = subsample_points(pts, mask, 8, torch.Generator().manual_seed(3))
        out = enc.read(sub, smask, t)[2]
    R = readings
    assert (
        h.shape == (2, R)
        and mu.shape == lv.shape == (2, R, enc.cfg.num_primitives, enc.cfg.latent_dim)
        and c.shape == (2, R, 3)
    )
    pair = heading_pair(out)
    torch.testing.assert_close(h[:, :2], pair)
    if R == 4:
        torch.testing.assert_close(h[:, 2:], pair + math.pi / 2)
    for b in range(2):
        for k in range(R):
            a = float(h[b, k])
            Rt = torch.tensor([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            turned = torch.einsum("ij,npj->npi", Rt, pts[b])
            with torch.no_grad():
                mu_ref, lv_ref, out_ref = enc.read(turned[None], mask[b : b + 1], t[b : b + 1])
            torch.testing.assert_close(mu[b, k], mu_ref[0], atol=1e-5, rtol=0)
            centre = Rt.T @ torch.tensor([float(out_ref[0, 4]), float(out_ref[0, 5]), 0.0])
            torch.testing.assert_close(c[b, k], centre, atol=1e-5, rtol=0)
    assert (c[..., 2] == 0).all()


def test_heading_read_over_turns_is_the_mean_of_the_turned_back_readings(heading_encoder):
    """Naive reference: with ``turns`` K, the heading pass reads K copies of the clouds turned by
    2 pi k / K (each its own subset of points, drawn in order from the generator); each reading's
    heading, less its turn, and the mean of the turned-back (cos h, sin h, cos 2h, sin 2h)."""
    enc, K = heading_encoder, 3
    pts, mask, t = _clouds(2, 4, 20)
    with torch.no_grad():
        h, mu, _, _ = enc.hypotheses(pts, mask, t, gen=torch.Generator().manual_seed(3), turns=K)
        g = torch.Generator().manual_seed(3)
        acc = torch.zeros(2, 4)
        for k in range(K):
            sub, smask = subsample_points(pts, mask, 8, g)
            a = 2 * math.pi * k / K
            Rt = torch.tensor([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            out = enc.read(torch.einsum("ij,bnpj->bnpi", Rt.T, sub), smask, t)[2]
            d = torch.atan2(out[:, 1], out[:, 0]) - a  # the reading's direction, turned back
            x = 0.5 * torch.atan2(out[:, 3], out[:, 2]) - a  # its axis, turned back
            r1, r2 = out[:, :2].norm(dim=-1), out[:, 2:4].norm(dim=-1)
            acc += torch.stack([r1 * torch.cos(d), r1 * torch.sin(d), r2 * torch.cos(2 * x), r2 * torch.sin(2 * x)], -1)
        ref = heading_pair(acc / K)
        one = enc.hypotheses(pts, mask, t, gen=torch.Generator().manual_seed(3))[0]
    torch.testing.assert_close(h, ref, atol=1e-5, rtol=0)
    assert not torch.allclose(h, one)  # the other turns moved the reading
    assert mu.shape == (2, 2, enc.cfg.num_primitives, enc.cfg.latent_dim)
    torch.testing.assert_close(mean_heading_outputs(out[:, None], torch.zeros(2, 1)), out[:, :4])
    with pytest.raises(ValueError, match="turns must be >= 1, got 0"):
        enc.hypotheses(pts, mask, t, turns=0)


def test_encoder_without_heading_refuses_hypotheses(pc_encoder):
    pts, mask, t = _clouds(1, 3, 10)
    with pytest.raises(ValueError, match="heading"):
        pc_encoder.hypotheses(pts, mask, t)
    assert (pc_encoder.read(pts, mask, t)[2] == 0).all()


def test_hypotheses_refuse_other_reading_counts(heading_encoder):
    pts, mask, t = _clouds(1, 3, 10)
    with pytest.raises(ValueError, match="readings must be 2 or 4, got 3"):
        heading_encoder.hypotheses(pts, mask, t, readings=3)


def test_cloud_centre_is_the_mean_of_frame_centroids():
    """Naive reference: frames with no points are skipped; every frame counts once, whatever its size."""
    pts, mask, _ = _clouds(2, 3, 6)
    mask[0, 1, 2:] = False  # frame of 2 points
    mask[1, 2] = False  # empty frame
    got = cloud_centre(pts, mask)
    for b in range(2):
        cents = [pts[b, i][mask[b, i]].mean(0) for i in range(3) if mask[b, i].any()]
        want = torch.stack(cents).mean(0)
        torch.testing.assert_close(got[b, :2], want[:2])
        assert got[b, 2] == 0

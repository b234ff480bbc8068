"""Stage 2: train the point-cloud encoder to map clouds into the frozen prior's latent space.

Loss (paper eq. 5): mean over primitives of KL(N(mu_j, sigma_j) || N(mu'_j, sigma'_j)) between
the parametric encoder's Gaussians (target, frozen) and the point-cloud encoder's. Training
clouds are sampled on the fly from the training motions' decimated meshes with, per batch, a
random frame rate (5-30 fps), density, Gaussian noise and partial (back-face culled,
1-3 views) clouds, so the encoder meets what users feed it.

Same run-folder layout, resume and logging as :mod:`primocap.train.prior`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from primocap.body.metrics import full_rotations
from primocap.body.registry import BodyArgs
from primocap.errors import PrimocapError
from primocap.geometry.rotations import angle_between, rotation_z, turn_about_z
from primocap.geometry.sampling import interpolate_barycentric, sample_surface_barycentric
from primocap.model.checkpoint import file_sha256, load_encoder, load_prior, save_checkpoint
from primocap.model.config import Normalisation
from primocap.model.pointnet import (
    PointCloudEncoder,
    PointEncoderConfig,
    cloud_centre,
    heading_targets,
    subsample_points,
)
from primocap.model.prior import kl_gaussians
from primocap.runtime import denormals_flushed
from primocap.train.data import Batch, MotionAugmentation, WindowSampler, motion_augmentations
from primocap.train.losses import decoded_float, joint_loss
from primocap.train.runstate import (
    RunConfig,
    WeightAverage,
    averaged,
    clear_run,
    jsonable,
    load_run_state,
    lr_at,
    plot_metrics,
    save_run_state,
    truncate_metrics,
)


@dataclass(kw_only=True)
class TrainMappingConfig(RunConfig, BodyArgs):
    """Train the point-cloud encoder (stage 2) into a frozen prior's latent space, on synthesized clouds."""

    prior: Path
    """The frozen motion-prior checkpoint."""
    data: Path
    """Motion cache (`primocap data prepare`)."""
    out: Path
    """Run folder."""
    steps: int = 4000
    batch_size: int = 16
    lr: float = 3e-4
    fps_range: tuple[float, float] = (5.0, 60.0)
    points_range: tuple[int, int] = (48, 256)
    """Points per frame fed to the encoder during training (larger clouds are subsampled at inference)."""
    max_frames: int = 48
    noise_mm_max: float = 10.0
    partial_prob: float = 0.3
    """Probability that a batch holds partial (back-face culled) clouds."""
    outlier_prob: float = 0.3
    """Probability that a batch has up to ``outliers_max`` of its points replaced by outliers
    (uniform in the clouds' bounding box grown by 0.3 m)."""
    outliers_max: float = 0.03
    shape_prob: float = 0.5
    """Probability that a window's clouds come from a random adult Anny phenotype (motion scaled
    by leg length) instead of the motion's own body (Anny bodies only)."""
    static_prob: float = 0.05
    """Probability that a window is replaced by its first frame held still."""
    tpose: float = 0.0
    """Probability that a window opens standing in a T-pose, as ``train prior --tpose``."""
    window_s: tuple[float, float] | None = None
    """Duration range of the training windows, seconds (None: the prior's, as in its
    normalisation). Validation keeps :class:`Normalisation`'s range (3-5 s) whatever the prior's,
    so that legs into priors trained on other windows compare."""
    balance: float = 0.0
    """Content balancing of the training clips, as ``train prior --balance``."""
    heading: bool = True
    """Train the encoder to read the window's heading and root centre too (needs a prior in a
    canonical heading): a heading pass on the clouds as given, the codes from the clouds turned
    to the true heading plus ``heading_jitter``."""
    heading_weight: float = 10.0
    """Weight of the squared error of (cos h, sin h, cos 2h, sin 2h), beside the KL of eq. 5."""
    centre_weight: float = 1000.0
    """Weight of the squared error of the root centre (normalised units)."""
    heading_jitter: float = 0.1
    """Standard deviation (radians) of the error added to the true heading before the clouds are
    turned for the codes' pass, as capture's predicted heading is never exact."""
    joints_weight: float = 0.0
    """Weight of the squared joint-position error (m^2, as ``train prior``'s joint term) of the
    motion the frozen decoder makes of the encoder's mean codes, beside the KL of eq. 5: the error
    capture starts from, rather than its distance in the latent space (0: off, eq. 5 alone)."""
    prior_augmentations: tuple[MotionAugmentation, ...] = ()
    """Those of the augmentations the frozen prior was trained with (as recorded in its
    checkpoint: ``speed`` time scaling, ``bounce`` vertical, ``jitter_deg`` joint offsets,
    ``mix_upper`` and ``mix_limbs`` body parts from other windows, ``reverse`` windows played
    backwards) that also vary the encoder's training motions, so that it meets the motions the
    prior decodes; none: the training clips as they are (mirrored, with still and T-pose windows)."""
    heading_plain: bool = False
    """With ``prior_augmentations``, read the heading from a second draw of windows as the clips
    show them (no augmentation), the codes and root centre from the augmented ones: the heading
    is learned on the motions capture meets, not on motions with their joints offset."""
    init_from_prior: bool = True
    """Without --init, start the encoder's transformer from the prior's parametric encoder."""
    init: Path | None = None
    """Start from this encoder checkpoint's weights (e.g. after fine-tuning its prior)."""

    def run(self):
        train_mapping(self)


def sample_clouds(
    body,
    faces,
    batch,
    norm: Normalisation,
    modelled,
    P: int,
    noise_m: float,
    partial: bool,
    gen: torch.Generator,
    shape: tuple[torch.Tensor, torch.Tensor] | None = None,
    outliers: float = 0.0,
):
    """Clouds (B, n, P, 3) normalised like the prior's translations, their mask (B, n, P), and
    per-window cloud centres (B, 3) (in normalised units, relative to the root-based centre; its
    height is minus the window's vertical move, the clouds being at world height).

    A window in a canonical heading is turned back by ``batch.heading``: clouds are seen as in
    the world, whatever frame the prior's latent codes use. ``shape``: (beta (B, S), scale (B,))
    to sample another body, its translations scaled; ``outliers``: the share of each frame's
    points replaced by uniform points in the clouds' bounding box grown by 0.3 m."""
    B, n = batch.t.shape
    R = full_rotations(batch.pose6d.reshape(B * n, *batch.pose6d.shape[2:]), modelled, body.num_joints)
    Rh = rotation_z(batch.heading.float())[:, None].expand(B, n, 3, 3).reshape(B * n, 3, 3)
    R[:, 0] = Rh @ R[:, 0]
    beta, scale = (batch.beta, torch.ones(B)) if shape is None else shape
    lift = torch.zeros(B, 3)  # the window's vertical move (Normalisation.height_ref): clouds at world height
    lift[:, 2] = batch.center[:, 2]
    T = (Rh @ (batch.trans.reshape(B * n, 3) * norm.trans_scale)[..., None])[..., 0] + lift.repeat_interleave(n, 0)
    T = T * scale.repeat_interleave(n)[:, None]
    beta = beta[:, None].expand(B, n, -1).reshape(B * n, -1)
    with torch.no_grad():
        V = body(beta, R, T).vertices  # (B n, V, 3) metres, centred like the window
    K = 2 * P if partial else P
    fi, bw = sample_surface_barycentric(V, faces, K, gen)
    fi, bw = torch.stack(fi), torch.stack(bw)
    pts = interpolate_barycentric(V, faces, fi, bw)  # (Bn, K, 3); fi also gives the normals below
    mask = torch.ones(B * n, K, dtype=torch.bool)
    if partial:
        tri = V[torch.arange(B * n)[:, None, None], faces[fi]]  # (Bn, K, 3, 3)
        normal = torch.linalg.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :], dim=-1)
        views = int(torch.randint(1, 4, (1,), generator=gen))
        ang = torch.rand(B, 1, generator=gen) * 2 * np.pi + torch.arange(views) * (2 * np.pi / views)
        cam = torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)], -1) * 3.0  # (B, views, 3)
        cam = cam[:, None].expand(B, n, views, 3).reshape(B * n, views, 3)
        facing = ((cam[:, None] - pts[:, :, None]) * normal[:, :, None]).sum(-1) > 0  # (Bn, K, views)
        mask = facing.any(-1)
        # keep the first P visible points
        order = torch.argsort((~mask).float() + torch.rand(mask.shape, generator=gen) * 0.5, dim=1)[:, :P]
        pts = torch.gather(pts, 1, order[..., None].expand(-1, -1, 3))
        mask = torch.gather(mask, 1, order)
    if noise_m > 0:
        pts = pts + torch.randn(pts.shape, generator=gen) * noise_m
    if outliers > 0:
        k = max(1, int(round(outliers * pts.shape[1])))
        lo = torch.where(mask[..., None], pts, torch.inf).amin(1) - 0.3  # (Bn, 3)
        hi = torch.where(mask[..., None], pts, -torch.inf).amax(1) + 0.3
        pts = pts.clone()
        pts[:, :k] = lo[:, None] + torch.rand(pts.shape[0], k, 3, generator=gen) * (hi - lo)[:, None]
        mask = mask.clone()
        mask[:, :k] = True
    pts = pts.reshape(B, n, -1, 3)
    mask = mask.reshape(B, n, -1)
    center = cloud_centre(pts, mask)
    ref = norm.height_ref or 0.0
    root = torch.zeros(B, 3)  # the root-based centre the prior decodes around, in these coordinates
    root[:, 2] = scale * (batch.center[:, 2] + ref) - ref
    return (pts - center[:, None, None]) / norm.trans_scale, mask, (center - root) / norm.trans_scale


def make_batch(sampler, body, faces, norm, modelled, cfg: TrainMappingConfig, step: int):
    rng = np.random.default_rng([cfg.seed, 7, step])
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + step)
    fps = rng.uniform(*cfg.fps_range)
    dur = rng.uniform(norm.window_min_s, norm.window_max_s)
    n = int(np.clip(round(fps * dur), 8, cfg.max_frames))
    items = [sampler.window(rng, duration=dur, frames=n) for _ in range(cfg.batch_size)]
    batch = sampler.mix(Batch(*(torch.stack(x) for x in zip(*items))), step)
    P = int(rng.integers(cfg.points_range[0], cfg.points_range[1] + 1))
    noise = rng.uniform(0, cfg.noise_mm_max) / 1000 if rng.random() < 0.5 else 0.0
    partial = bool(rng.random() < cfg.partial_prob)
    outliers = rng.uniform(0, cfg.outliers_max) if rng.random() < cfg.outlier_prob else 0.0
    shape = random_shapes(body, batch.beta, cfg.shape_prob, rng) if cfg.shape_prob > 0 else None
    pts, mask, centre = sample_clouds(body, faces, batch, norm, modelled, P, noise, partial, gen, shape, outliers)
    return batch, pts, mask, centre


def random_shapes(body, beta: torch.Tensor, prob: float, rng) -> tuple[torch.Tensor, torch.Tensor] | None:
    """With probability ``prob`` per window, a random adult Anny phenotype (as ``synth --shape
    random``) and the leg-length ratio that scales its motion: (beta (B, S), scale (B,)), or None
    (no window drawn, or not an Anny body)."""
    from primocap.body.anny import PHENOTYPE_LABELS, phenotype_to_beta
    from primocap.data.synth import random_adult_phenotypes

    if not body.body_id.startswith("anny") or body.shape_dim != len(PHENOTYPE_LABELS):
        return None
    pick = torch.as_tensor(rng.random(len(beta)) < prob)
    if not bool(pick.any()):
        return None
    phen = random_adult_phenotypes(rng, len(beta))
    new = torch.where(pick[:, None], phenotype_to_beta(torch.as_tensor(phen)).float(), beta)
    with torch.no_grad():
        scale = body.leg_length(new) / body.leg_length(beta)
    return new, scale


def train_mapping(cfg: TrainMappingConfig) -> Path:
    """Run ``cfg``'s training (denormals flushed while it runs) -> its run folder."""
    with denormals_flushed():
        return _train_mapping(cfg)


def _train_mapping(cfg: TrainMappingConfig) -> Path:
    from primocap.data.prepare import MotionCache
    from primocap.model.checkpoint import prior_meta

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if cfg.steps < 1 or cfg.batch_size < 1:
        raise PrimocapError("--steps and --batch-size must be >= 1")
    for name in ("balance", "tpose", "static_prob"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise PrimocapError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(cfg, name)}")
    if not cfg.joints_weight >= 0:
        raise PrimocapError(f"--joints-weight must be >= 0, got {cfg.joints_weight}")
    if out.exists() and not (cfg.resume or cfg.force):
        raise PrimocapError("run folder exists; pass --resume to continue it or --force to start afresh", out)
    body = cfg.load_body("decimated")
    prior, pmeta = load_prior(cfg.prior, body)
    prior_sha = file_sha256(cfg.prior)
    for p in prior.parameters():
        p.requires_grad_(False)
    norm = Normalisation(**pmeta["normalisation"])
    windows = norm.with_windows(cfg.window_s)
    default = Normalisation()
    val_norm = norm.with_windows((default.window_min_s, default.window_max_s))
    cache = MotionCache.load(cfg.data)
    if cache.meta["body_model"] != body.body_id:
        raise PrimocapError(f"cache is for body {cache.meta['body_model']}, training uses {body.body_id}", cfg.data)
    modelled = body.modelled_indices
    faces = body.faces()
    if cfg.heading and not norm.canonical_heading:
        raise PrimocapError(
            "--heading needs a prior trained in a canonical heading; pass --no-heading for this prior", cfg.prior
        )
    pcfg = PointEncoderConfig(heading=cfg.heading, height=cfg.heading and norm.height_ref is not None)
    torch.manual_seed(cfg.seed)
    enc = PointCloudEncoder(prior.cfg, pcfg)
    opt = torch.optim.AdamW(enc.parameters(), lr=cfg.lr)
    step, best = 0, float("inf")
    metrics_path = out / "metrics.jsonl"

    def meta_for():
        m = prior_meta(
            prior.cfg, norm, body, pmeta["licence"], step, {"train": jsonable(asdict(cfg)), "prior": str(cfg.prior)}
        )
        m["kind"] = "pointcloud-encoder"
        m["pointnet"] = asdict(pcfg)
        m["prior_sha256"] = prior_sha
        return m

    average = WeightAverage(enc, cfg.ema) if cfg.ema else None
    if cfg.resume and (out / "ckpt").exists():
        step, best, _ = load_run_state(out, enc, opt, average)
        truncate_metrics(metrics_path, step)
        print(f"resuming {out} at step {step}")
    else:
        if cfg.init is not None:
            init_encoder(enc, cfg.init, body)
        elif cfg.init_from_prior:
            init_from_parametric(enc, prior)
        average = WeightAverage(enc, cfg.ema) if cfg.ema else None
        clear_run(out)
    augment = {}
    if cfg.prior_augmentations:
        if "train" not in pmeta.get("extra", {}):
            raise PrimocapError("--prior-augmentations: the prior's checkpoint records no training options", cfg.prior)
        recorded = pmeta["extra"]["train"]
        augment = motion_augmentations({k: recorded[k] for k in cfg.prior_augmentations if k in recorded}, body)
    if cfg.heading_plain and not (cfg.heading and augment):
        raise PrimocapError("--heading-plain needs --heading and --prior-augmentations")

    def training_windows(seed: int, **kw) -> WindowSampler:
        return WindowSampler(
            cache,
            "train",
            modelled,
            windows,
            mirror=True,
            seed=seed,
            still=cfg.static_prob,
            balance=cfg.balance,
            tpose=cfg.tpose,
            tpose_rotations=body.t_pose(),
            **kw,
        )

    sampler = training_windows(cfg.seed, **augment)
    plain = training_windows(cfg.seed + 2) if cfg.heading_plain else None  # the heading pass's, unaugmented
    val = (
        WindowSampler(cache, "val", modelled, val_norm, mirror=False, seed=cfg.seed + 1)
        if cache.clip_indices("val")
        else None
    )
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc="train mapping", unit="step", disable=None)
    while step < cfg.steps:
        batch, pts, mask, centre = make_batch(sampler, body, faces, windows, modelled, cfg, step)
        with torch.no_grad():
            mu, lv = prior.encoder(batch.pose6d, batch.trans, batch.t)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        gen = torch.Generator().manual_seed(cfg.seed * 104729 + step)
        seen = make_batch(plain, body, faces, windows, modelled, cfg, step)[:3] if plain is not None else None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            terms = mapping_losses(enc, cfg, (mu, lv), batch, pts, mask, centre, gen, (prior, body, norm), seen)
        loss = terms["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(enc.parameters(), 1.0)
        opt.step()
        if average is not None:
            average.update(enc)
        step += 1
        bar.update()
        if step % cfg.log_every == 0 or step % cfg.val_every == 0 or step == cfg.steps:
            rec = {
                "step": step,
                "lr": opt.param_groups[0]["lr"],
                "time_s": round(time.time() - t0, 1),
                "total": float(loss.detach()),
            }
            rec |= {k: float(v.detach()) for k, v in terms.items()}
            if val is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                enc.eval()
                with averaged(enc, average):
                    vals = [
                        validate(
                            enc, prior, make_batch(val, body, faces, val_norm, modelled, cfg, 10_000_000 + i), norm
                        )
                        for i in range(4)
                    ]
                    rec |= {f"val_{k}": float(np.mean([v[k] for v in vals])) for k in vals[0]}
                    if rec["val_kl"] < best:
                        best = rec["val_kl"]
                        save_checkpoint(out / "best.safetensors", enc, meta_for())
                enc.train()
            with open(metrics_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            bar.set_postfix(kl=f"{rec['total']:.2f}")
        stop = cfg.max_minutes is not None and (time.time() - t0) / 60 > cfg.max_minutes
        if step % cfg.ckpt_every == 0 or step == cfg.steps or stop:
            save_run_state(out, enc, meta_for(), opt, step, best, average)
        if stop:
            break
    bar.close()
    if not (out / "best.safetensors").exists():
        with averaged(enc, average):
            save_checkpoint(out / "best.safetensors", enc, meta_for())
    plot_metrics(metrics_path, out / "loss.png")
    return out


def mapping_losses(
    enc, cfg: TrainMappingConfig, target, batch, pts, mask, centre, gen, decoding=None, seen=None
) -> dict[str, torch.Tensor]:
    """Eq. 5's KL to the parametric encoder's Gaussians ``target`` (mu, logvar), and with
    ``cfg.heading`` the heading error (on the clouds as given, or on ``seen``: other windows'
    (batch, clouds, mask)) and the root-centre error (on the clouds turned to the true heading
    plus jitter, which also give the codes); with ``cfg.joints_weight`` the joint-position error
    of the codes' means decoded by ``decoding`` (prior, body, normalisation); ``total``: their
    weighted sum, the training loss."""
    mu, lv = target
    if not cfg.heading:
        mu2, lv2 = enc(pts, mask, batch.t)
        kl = kl_gaussians(mu, lv, mu2.float(), lv2.float())
        terms = {"kl": kl, "total": kl}
    else:
        hb, hp, hm = (batch, pts, mask) if seen is None else seen
        sub, smask = subsample_points(hp, hm, enc.pcfg.heading_points, gen)
        out1 = enc.read(sub, smask, hb.t)[2].float()
        heading = (out1[:, :4] - heading_targets(hb.heading.float())).pow(2).sum(-1).mean()
        h = batch.heading.float()
        hc = h + torch.randn(h.shape, generator=gen) * cfg.heading_jitter
        mu2, lv2, out2 = enc.read(turn_about_z(pts, -hc), mask, batch.t)
        root = turn_about_z(-centre, -hc)  # root centre from the clouds' centre, turned frame
        k = 3 if enc.pcfg.height else 2
        centre_err = (out2.float()[:, 4 : 4 + k] - root[:, :k]).pow(2).sum(-1).mean()
        kl = kl_gaussians(mu, lv, mu2.float(), lv2.float())
        total = kl + cfg.heading_weight * heading + cfg.centre_weight * centre_err
        terms = {"kl": kl, "heading": heading, "centre": centre_err, "total": total}
    if cfg.joints_weight > 0:
        if decoding is None:
            raise ValueError("joints_weight > 0 needs decoding=(prior, body, norm)")
        prior, body, norm = decoding
        dec = decoded_float(prior.decoder(mu2, batch.beta, batch.t))
        with torch.autocast("cpu", enabled=False):  # forward kinematics in float32, as in train prior
            terms["joints"] = joint_loss(body, dec, batch, norm)
        terms["total"] = terms["total"] + cfg.joints_weight * terms["joints"]
    return terms


@torch.no_grad()
def validate(enc, prior, batch_pts, norm: Normalisation) -> dict[str, float]:
    """One validation batch read as capture reads it: ``kl`` (eq. 5; with the heading, of the
    better of the two front/back readings), and for a heading encoder the heading error of the
    predicted direction and of the better reading (degrees) and the root-centre error (mm;
    ``height_mm`` for the vertical move with ``height``)."""
    batch, pts, mask, centre = batch_pts
    m1, l1 = prior.encoder(batch.pose6d, batch.trans, batch.t)
    if not enc.pcfg.heading:
        m2, l2 = enc(pts, mask, batch.t)
        return {"kl": float(kl_gaussians(m1, l1, m2, l2))}
    h, m2, l2, c = enc.hypotheses(pts, mask, batch.t, gen=torch.Generator().manual_seed(0))
    kl = torch.stack([kl_gaussians(m1, l1, m2[:, k], l2[:, k], reduce=False) for k in range(2)], 1)  # (B, 2)
    best = kl.argmin(1)
    err = torch.rad2deg(angle_between(h, batch.heading[:, None]))  # (B, 2)
    b = torch.arange(len(best))
    cerr = (c[b, best] - (-centre)).abs() * norm.trans_scale * 1000
    out = {
        "kl": float(kl[b, best].mean()),
        "heading_deg": float(err[:, 0].mean()),
        "heading_best_deg": float(err[b, best].mean()),
        "centre_mm": float(cerr[:, :2].norm(dim=-1).mean()),
    }
    if enc.pcfg.height:
        out["height_mm"] = float(cerr[:, 2].mean())
    return out


def init_encoder(enc: PointCloudEncoder, path: Path, body) -> None:
    """Start ``enc`` from an encoder checkpoint of the same architecture (strictly); one without
    the height output (``PointEncoderConfig.height``) gives all but that output, which starts at 0
    (a warm start into a prior retrained with ``Normalisation.height_ref``)."""
    from primocap.model.checkpoint import read_checkpoint
    from primocap.train.prior import init_weights

    stored = dict(read_checkpoint(path)[0].get("pointnet") or {})
    with_height = stored.get("height", False)
    src = enc if with_height or not enc.pcfg.height else PointCloudEncoder(enc.cfg, replace(enc.pcfg, height=False))
    want = json.loads(json.dumps(asdict(src.pcfg)))
    if "height" not in stored:  # encoders saved before the option
        want.pop("height")
    expect = {"kind": "pointcloud-encoder", "pointnet": want}
    init_weights(src, path, asdict(enc.cfg), body, expect, "point-cloud encoder of this architecture")
    if src is not enc:
        state = src.state_dict()
        for k in ("frame_head.weight", "frame_head.bias"):
            state[k] = torch.cat([state[k], torch.zeros_like(state[k][:1])])
        enc.load_state_dict(state, strict=True)


def init_from_parametric(enc: PointCloudEncoder, prior) -> None:
    """Copy the prior's parametric-encoder transformer into ``enc`` (all but its input layer,
    whose width differs): the point-cloud encoder starts from a map into the same latent space."""
    src = {k: v for k, v in prior.encoder.seq.state_dict().items() if not k.startswith("embed.")}
    missing, unexpected = enc.seq.load_state_dict(src, strict=False)
    assert not unexpected and all(k.startswith("embed.") for k in missing), (missing, unexpected)


__all__ = ["TrainMappingConfig", "load_encoder", "train_mapping"]

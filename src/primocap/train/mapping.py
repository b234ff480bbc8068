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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from primocap.errors import PrimocapError
from primocap.geometry.sampling import interpolate_barycentric, sample_surface_barycentric
from primocap.geometry.rotations import rotation_z
from primocap.model.checkpoint import load_prior, read_checkpoint, save_checkpoint
from primocap.model.config import Normalisation
from primocap.model.pointnet import PointCloudEncoder, PointEncoderConfig
from primocap.model.prior import kl_gaussians
from primocap.train.data import WindowSampler
from primocap.train.runstate import clear_run, jsonable, load_run_state, lr_at, plot_metrics, save_run_state, truncate_metrics
from primocap.body.metrics import full_rotations


@dataclass
class TrainMappingConfig:
    """Train the point-cloud encoder (stage 2) into a frozen prior's latent space, on synthesized clouds."""

    prior: Path
    """The frozen motion-prior checkpoint."""
    data: Path
    """Motion cache (`primocap data prepare`)."""
    out: Path
    """Run folder."""
    steps: int = 4000
    batch_size: int = 16
    fps_range: tuple[float, float] = (5.0, 30.0)
    points_range: tuple[int, int] = (48, 256)
    """Points per frame fed to the encoder during training (larger clouds are subsampled at inference)."""
    max_frames: int = 48
    noise_mm_max: float = 10.0
    partial_prob: float = 0.3
    """Probability that a batch holds partial (back-face culled) clouds."""
    lr: float = 3e-4
    warmup_steps: int = 200
    val_every: int = 500
    ckpt_every: int = 250
    log_every: int = 25
    seed: int = 0
    max_minutes: float | None = None
    bf16: bool = True
    resume: bool = False
    force: bool = False
    init: Path | None = None
    """Start from this encoder checkpoint's weights (e.g. after fine-tuning its prior)."""
    threads: int | None = None

    def run(self):
        train_mapping(self)


def sample_clouds(body, faces, batch, norm: Normalisation, modelled, P: int, noise_m: float, partial: bool, gen: torch.Generator):
    """Clouds (B, n, P, 3) normalised like the prior's translations, their mask (B, n, P), and
    per-window cloud centres (B, 3) (in normalised units, relative to the root-based centre).

    A window in a canonical heading is turned back by ``batch.heading``: clouds are seen as in
    the world, whatever frame the prior's latent codes use."""
    B, n = batch.t.shape
    R = full_rotations(batch.pose6d.reshape(B * n, *batch.pose6d.shape[2:]), modelled, body.num_joints)
    Rh = rotation_z(batch.heading.float())[:, None].expand(B, n, 3, 3).reshape(B * n, 3, 3)
    R[:, 0] = Rh @ R[:, 0]
    T = (Rh @ (batch.trans.reshape(B * n, 3) * norm.trans_scale)[..., None])[..., 0]
    beta = batch.beta[:, None].expand(B, n, -1).reshape(B * n, -1)
    with torch.no_grad():
        V = body(beta, R, T).vertices  # (B n, V, 3) metres, centred like the window
    K = 2 * P if partial else P
    fi, bw = sample_surface_barycentric(V, faces, K, gen)
    fi, bw = torch.stack(fi), torch.stack(bw)
    pts = interpolate_barycentric(V, faces, fi, bw)  # (Bn, K, 3)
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
    pts = pts.reshape(B, n, -1, 3)
    mask = mask.reshape(B, n, -1)
    center = cloud_center(pts, mask)
    return (pts - center[:, None, None]) / norm.trans_scale, mask, center / norm.trans_scale


def cloud_center(pts: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, n, P, 3), (B, n, P) -> (B, 3): mean over frames of the cloud centroids, horizontal only."""
    w = mask.float()[..., None]
    c = (pts * w).sum(2) / w.sum(2).clamp_min(1)  # (B, n, 3)
    valid = (mask.any(-1)).float()[..., None]
    c = (c * valid).sum(1) / valid.sum(1).clamp_min(1)
    return c * torch.tensor([1.0, 1.0, 0.0])


def make_batch(sampler, body, faces, norm, modelled, cfg: TrainMappingConfig, step: int):
    rng = np.random.default_rng([cfg.seed, 7, step])
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + step)
    fps = rng.uniform(*cfg.fps_range)
    dur = rng.uniform(norm.window_min_s, norm.window_max_s)
    n = int(np.clip(round(fps * dur), 8, cfg.max_frames))
    items = [sampler.window(rng, duration=dur, frames=n) for _ in range(cfg.batch_size)]
    from primocap.train.data import Batch

    batch = Batch(*(torch.stack(x) for x in zip(*items)))
    P = int(rng.integers(cfg.points_range[0], cfg.points_range[1] + 1))
    noise = rng.uniform(0, cfg.noise_mm_max) / 1000 if rng.random() < 0.5 else 0.0
    partial = bool(rng.random() < cfg.partial_prob)
    pts, mask, _ = sample_clouds(body, faces, batch, norm, modelled, P, noise, partial, gen)
    return batch, pts, mask


def train_mapping(cfg: TrainMappingConfig) -> Path:
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.model.checkpoint import prior_meta

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if cfg.steps < 1 or cfg.batch_size < 1:
        raise PrimocapError("--steps and --batch-size must be >= 1")
    if out.exists() and not (cfg.resume or cfg.force):
        raise PrimocapError("run folder exists; pass --resume to continue it or --force to start afresh", out)
    body = load_body("anny", resolution="decimated")
    prior, pmeta = load_prior(cfg.prior, body)
    for p in prior.parameters():
        p.requires_grad_(False)
    norm = Normalisation(**pmeta["normalisation"])
    cache = MotionCache.load(cfg.data)
    modelled = body.modelled_indices
    faces = body.faces()
    pcfg = PointEncoderConfig()
    torch.manual_seed(cfg.seed)
    enc = PointCloudEncoder(prior.cfg, pcfg)
    opt = torch.optim.AdamW(enc.parameters(), lr=cfg.lr)
    step, best = 0, float("inf")
    metrics_path = out / "metrics.jsonl"

    def meta_for():
        m = prior_meta(prior.cfg, norm, body, pmeta["licence"], step, {"train": jsonable(asdict(cfg)), "prior": str(cfg.prior)})
        m["kind"] = "pointcloud-encoder"
        m["pointnet"] = asdict(pcfg)
        return m

    if cfg.resume and (out / "ckpt").exists():
        step, best, _ = load_run_state(out, enc, opt)
        truncate_metrics(metrics_path, step)
        print(f"resuming {out} at step {step}")
    else:
        if cfg.init is not None:
            from primocap.train.prior import init_weights

            expect = {"kind": "pointcloud-encoder", "pointnet": json.loads(json.dumps(asdict(pcfg)))}
            init_weights(enc, cfg.init, asdict(prior.cfg), body, expect, "point-cloud encoder of this architecture")
        clear_run(out)
    sampler = WindowSampler(cache, "train", modelled, norm, mirror=True, seed=cfg.seed)
    val = WindowSampler(cache, "val", modelled, norm, mirror=False, seed=cfg.seed + 1) if cache.clip_indices("val") else None
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc="train mapping", unit="step", disable=None)
    while step < cfg.steps:
        batch, pts, mask = make_batch(sampler, body, faces, norm, modelled, cfg, step)
        with torch.no_grad():
            mu, lv = prior.encoder(batch.pose6d, batch.trans, batch.t)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            mu2, lv2 = enc(pts, mask, batch.t)
        loss = kl_gaussians(mu, lv, mu2.float(), lv2.float())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(enc.parameters(), 1.0)
        opt.step()
        step += 1
        bar.update()
        if step % cfg.log_every == 0 or step % cfg.val_every == 0 or step == cfg.steps:
            rec = {"step": step, "lr": opt.param_groups[0]["lr"], "time_s": round(time.time() - t0, 1), "total": float(loss.detach())}
            if val is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                enc.eval()
                vl = []
                with torch.no_grad():
                    for i in range(4):
                        b, p, mk = make_batch(val, body, faces, norm, modelled, cfg, 10_000_000 + i)
                        m1, l1 = prior.encoder(b.pose6d, b.trans, b.t)
                        m2, l2 = enc(p, mk, b.t)
                        vl.append(float(kl_gaussians(m1, l1, m2, l2)))
                enc.train()
                rec["val_kl"] = float(np.mean(vl))
                if rec["val_kl"] < best:
                    best = rec["val_kl"]
                    save_checkpoint(out / "best.safetensors", enc, meta_for())
            with open(metrics_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            bar.set_postfix(kl=f"{rec['total']:.2f}")
        stop = cfg.max_minutes is not None and (time.time() - t0) / 60 > cfg.max_minutes
        if step % cfg.ckpt_every == 0 or step == cfg.steps or stop:
            save_run_state(out, enc, meta_for(), opt, step, best)
        if stop:
            break
    bar.close()
    if not (out / "best.safetensors").exists():
        save_checkpoint(out / "best.safetensors", enc, meta_for())
    plot_metrics(metrics_path, out / "loss.png")
    return out


def load_encoder(path, body=None):
    """-> (PointCloudEncoder in eval mode, metadata), strictly loaded."""
    from primocap.model.checkpoint import check_body

    meta, state = read_checkpoint(path)
    if meta.get("kind") != "pointcloud-encoder":
        raise PrimocapError(f"checkpoint holds a {meta.get('kind')!r}, not a point-cloud encoder", path)
    check_body(meta, body, path)
    pc = meta.get("pointnet", {})
    from primocap.model.checkpoint import config_from_meta

    enc = PointCloudEncoder(config_from_meta(meta, path), PointEncoderConfig(widths=tuple(pc.get("widths", (64, 128, 128))), max_points=pc.get("max_points", 256)))
    try:
        enc.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise PrimocapError(f"checkpoint weights do not match its config ({str(e).splitlines()[0]})", path) from None
    return enc.eval(), meta

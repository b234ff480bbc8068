"""Train the per-frame pose VAE (baseline prior) on the frames of a motion cache."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from primocap.errors import PrimocapError
from primocap.geometry.rotations import mirror_x, rotmat_to_6d, sixd_to_rotmat
from primocap.model.checkpoint import read_checkpoint, save_checkpoint
from primocap.model.pose_vae import PoseVAE, PoseVAEConfig
from primocap.model.prior import kl_standard_normal


@dataclass
class TrainPoseVAEConfig:
    data: Path
    """Motion cache."""
    out: Path
    """Checkpoint file to write (.safetensors)."""
    steps: int = 3000
    batch_size: int = 512
    lr: float = 1e-3
    kl: float = 5e-3
    seed: int = 0
    force: bool = False

    def run(self):
        train_pose_vae(self)


def train_pose_vae(cfg: TrainPoseVAEConfig) -> Path:
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache

    out = Path(cfg.out)
    if out.exists() and not cfg.force:
        raise PrimocapError("output exists; pass --force to overwrite it", out)
    body = load_body("anny", "decimated")
    cache = MotionCache.load(cfg.data)
    joints = body.modelled_indices[1:]
    clips = cache.clip_indices("train")
    rows = np.concatenate([np.arange(cache.offsets[c], cache.offsets[c + 1]) for c in clips])
    pcfg = PoseVAEConfig(num_joints=len(joints))
    torch.manual_seed(cfg.seed)
    model = PoseVAE(pcfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.time()
    for step in tqdm(range(cfg.steps), desc="train pose VAE", disable=None):
        idx = np.sort(rng.choice(rows, cfg.batch_size))
        x = torch.from_numpy(np.asarray(cache.rot6d[idx], dtype=np.float32))[:, joints]
        R = sixd_to_rotmat(x)
        if rng.random() < 0.5:  # mirror
            from primocap.train.data import mirror_permutation

            perm = mirror_permutation(body.joint_names)
            sub = [joints.index(perm[j]) for j in joints]
            R = mirror_x(R)[:, sub]
        x = rotmat_to_6d(R)
        mu, lv = model.encode(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * lv)
        Rh = model.decode(z)
        loss = (Rh - R).pow(2).mean() + cfg.kl * kl_standard_normal(mu, lv) / pcfg.latent_dim
        for g in opt.param_groups:
            g["lr"] = cfg.lr * (0.1 + 0.9 * (1 - step / cfg.steps))
        opt.zero_grad()
        loss.backward()
        opt.step()
    meta = {
        "kind": "pose-vae",
        "config": asdict(pcfg),
        "body_model": body.body_id,
        "joints": [body.joint_names[j] for j in joints],
        "licence": "; ".join(cache.meta["licence"]),
        "step": cfg.steps,
        "final_loss": float(loss),
        "seconds": time.time() - t0,
    }
    save_checkpoint(out, model, meta, force=cfg.force)
    print(json.dumps({"final_loss": float(loss), "seconds": round(time.time() - t0, 1)}))
    return out


def load_pose_vae(path, body=None):
    meta, state = read_checkpoint(path)
    if meta.get("kind") != "pose-vae":
        raise PrimocapError(f"checkpoint holds a {meta.get('kind')!r}, not a pose VAE", path)
    if body is not None and meta["body_model"] != body.body_id:
        raise PrimocapError(f"pose VAE was trained for {meta['body_model']}, not {body.body_id}", path)
    model = PoseVAE(PoseVAEConfig(**meta["config"]))
    model.load_state_dict(state, strict=True)
    return model.eval(), meta

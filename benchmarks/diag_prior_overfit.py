"""How fast can the prior fit a fixed handful of training windows? (an optimisation-speed check)

    python benchmarks/diag_prior_overfit.py CACHE [--preset cpu] [--batch 16] [--steps 800] [--lr 3e-4]
        [--kl 1e-4] [--no-sample] [--fp32] [--grad-clip 1.0]

Trains a fresh prior of ``--preset`` on one fixed batch of ``--batch`` training windows (64
frames each, the losses of ``primocap train prior``, KL without annealing) and prints, every 100
steps, the pose loss, the per-segment loss, the KL, the gradient norm (before clipping) and the MPJPE (mm) of the batch decoded from
the means. ``--kl 0 --no-sample`` makes it a plain autoencoder.
"""

from __future__ import annotations

import argparse
import functools
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--kl", type=float, default=1e-4)
    ap.add_argument("--vertex", type=float, default=10.0, help="lambda_3D (0: no per-vertex loss)")
    ap.add_argument("--no-sample", action="store_true", help="decode the means (no reparametrisation noise)")
    ap.add_argument("--fp32", action="store_true", help="no bf16 autocast")
    ap.add_argument("--grad-clip", type=float, default=1.0, help="gradient norm clip (as primocap train prior)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.model.config import Normalisation, preset
    from primocap.model.prior import MotionPrior
    from primocap.train.data import WindowSampler
    from primocap.train.losses import LossWeights
    from primocap.train.prior import mpjpe_batch, training_step

    torch.manual_seed(0)
    body = load_body("anny", resolution="decimated")
    cache = MotionCache.load(a.cache)
    mod = body.modelled_indices
    norm = Normalisation(frames=64)
    model = MotionPrior(preset(a.preset, num_joints=len(mod), shape_dim=body.shape_dim))
    print(f"{a.preset}: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters, {a.batch} fixed windows")
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr)
    b = WindowSampler(cache, "train", mod, norm, mirror=False, seed=5).batch(0, a.batch)
    w = LossWeights(kl=a.kl, kl_anneal_steps=0, vertex=a.vertex)
    gen = torch.Generator().manual_seed(0)
    t0 = time.time()
    print("| step | seconds | pose loss | segment loss | KL | gradient norm | MPJPE (mm) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    net = functools.partial(model, sample=not a.no_sample)
    for step in range(1, a.steps + 1):
        L = training_step(net, model, opt, b, body, mod, norm, w, step, 64 if a.vertex else 0, gen, bf16=not a.fp32, grad_clip=a.grad_clip)
        L = {k: float(v.detach()) for k, v in L.items()}
        if step % 100 == 0 or step == 1:
            model.eval()
            with torch.no_grad():
                d2, _, _ = model(b.pose6d, b.trans, b.t, b.beta, sample=False)
            model.train()
            print(f"| {step} | {time.time() - t0:.0f} | {L['rec_pose']:.4f} | {L['segment']:.4f} | "
                  f"{L['kl']:.0f} | {L['grad_norm']:.2f} | {mpjpe_batch(body, d2, b, mod, norm):.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()

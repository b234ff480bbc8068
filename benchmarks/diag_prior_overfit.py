"""How fast does the prior fit a fixed handful of training windows? What does each part of the recipe buy?

    python benchmarks/diag_prior_overfit.py CACHE [--recipes shipped,new,...] [--steps 400] [--every 100]
        [--batch 16] [--vae] [--cosine] [--threads 1]

Trains a fresh prior on one fixed batch of ``--batch`` training windows (64 frames each, seed 5)
as a plain auto-encoder (decoding the means, no KL; ``--vae`` adds the KL of ``primocap train
prior`` and sampling) and prints, for each recipe, a table row every ``--every`` steps: global
MPJPE, root position, local MPJPE (ground-truth root put back), root orientation (see
:mod:`primocap.body.metrics`), the 6D pose loss and the gradient norm before clipping. The learning
rate is constant unless ``--cosine`` (as ``primocap train prior``, without the warm-up).

Recipes: ``shipped`` is the first prior's recipe (``cpu-v1`` preset, random yaw per window,
per-vertex term on 64 frames, lr 3e-4, absolute heights); ``new`` is ``primocap train prior``'s
defaults with the ``cpu`` preset (windows moved to the reference height); ``new-X`` is ``new``
with one part switched back (see :data:`RECIPES`).
Dropout and time-scaling are off in every recipe: they regularise, they do not speed fitting.
"""

from __future__ import annotations

import argparse
import time
from types import SimpleNamespace

import torch

from primocap.model.config import PRESETS

# the cpu-m16 preset's differences from cpu, applied through the script's cpu base
M16 = {k: getattr(PRESETS["cpu-m16"], k) for k in ("num_primitives", "latent_dim", "blend_top_k")}
# name -> (preset overrides, training overrides), applied on top of the new recipe
SHIPPED_MODEL = dict(
    query_time_bias=False, encoder_norm=False, encoder_time_frequencies=None, segment_time=False, time_frequencies=8
)
RECIPES = {
    "shipped": (SHIPPED_MODEL, dict(canonical=False, vertex_frames=64, joints=0.0, lr=3e-4, height_ref=None)),
    "new": ({}, {}),
    "new-vertex64": ({}, dict(vertex_frames=64, joints=0.0)),
    "new-random-yaw": ({}, dict(canonical=False)),
    "new-no-query-bias": (dict(query_time_bias=False), {}),
    "new-no-encoder-norm": (dict(encoder_norm=False), {}),
    "new-shipped-time-encoding": (dict(encoder_time_frequencies=None, segment_time=False, time_frequencies=8), {}),
    "new-absolute-height": ({}, dict(height_ref=None)),
    "new-lr3e-4": ({}, dict(lr=3e-4)),
    "new-joints1": ({}, dict(joints=1.0)),
    "new-no-3d": ({}, dict(joints=0.0)),
    "new-clip10": ({}, dict(clip=10.0)),
    "new-joints3": ({}, dict(joints=3.0)),
    "new-j1-trans10": ({}, dict(joints=1.0, trans=10.0)),
    "new-m16": (M16, {}),
    "new-m16-local1": (M16, dict(local_joints=1.0)),
    "new-m16-local1-root5": (M16, dict(local_joints=1.0, root=5.0)),
}


def run(cache, body, name: str, a) -> list[dict]:
    from primocap.model.config import Normalisation, preset
    from primocap.model.prior import MotionPrior
    from primocap.train.data import WindowSampler
    from primocap.train.losses import LossWeights
    from primocap.train.prior import TrainPriorConfig, batch_errors, training_step
    from primocap.train.runstate import lr_at

    model_over, train_over = RECIPES[name]
    defaults = TrainPriorConfig(data=a.cache, out=a.cache)
    tr = dict(
        canonical=defaults.canonical_heading,
        height_ref=defaults.height_ref,
        vertex_frames=defaults.vertex_frames,
        joints=LossWeights().joints,
        lr=defaults.lr,
        clip=defaults.grad_clip,
        trans=LossWeights().trans,
        local_joints=LossWeights().local_joints,
        root=LossWeights().root,
    )
    tr.update(train_over)
    torch.manual_seed(0)
    mod = body.modelled_indices
    norm = Normalisation(frames=64, canonical_heading=tr["canonical"], height_ref=tr["height_ref"])
    model = MotionPrior(preset("cpu", num_joints=len(mod), shape_dim=body.shape_dim, dropout=0.0, **model_over))
    opt = torch.optim.AdamW(model.parameters(), lr=tr["lr"])
    b = WindowSampler(cache, "train", mod, norm, mirror=False, seed=5).batch(0, a.batch)
    w = LossWeights(
        kl=1e-4 if a.vae else 0.0,
        kl_anneal_steps=0,
        **{k: tr[k] for k in ("joints", "trans", "local_joints", "root")},
    )
    gen = torch.Generator().manual_seed(0)
    net = lambda *x: model(*x, sample=a.vae)  # noqa: E731
    rows, t0 = [], time.time()
    schedule = SimpleNamespace(lr=tr["lr"], warmup_steps=0, steps=a.steps)
    for step in range(1, a.steps + 1):
        if a.cosine:
            for g in opt.param_groups:
                g["lr"] = lr_at(step - 1, schedule)
        L = training_step(net, model, opt, b, body, mod, norm, w, step, tr["vertex_frames"], gen, grad_clip=tr["clip"])
        if step % a.every == 0 or step == a.steps:
            model.eval()
            with torch.no_grad():
                d2, _, _ = model(b.pose6d, b.trans, b.t, b.beta, sample=False)
            model.train()
            r = {"recipe": name, "step": step, "s": time.time() - t0, **batch_errors(body, d2, b, norm)}
            r.update(pose=float(L["rec_pose"].detach()), grad=float(L["grad_norm"]))
            rows.append(r)
            print(
                f"| {name} | {step} | {r['s']:.0f} | {r['mpjpe_mm']:.1f} | {r['root_mm']:.1f} | {r['local_mm']:.1f} | "
                f"{r['root_deg']:.1f} | {r['pose']:.4f} | {r['grad']:.2f} |",
                flush=True,
            )
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--recipes", default=",".join(RECIPES), help=f"comma-separated, of: {', '.join(RECIPES)}")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--vae", action="store_true", help="KL 1e-4 and sampled codes instead of a plain auto-encoder")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--cosine", action="store_true", help="the learning rate of `train prior`: a cosine to lr / 10 over --steps"
    )
    a = ap.parse_args()
    from primocap.runtime import configure_cpu

    configure_cpu(a.threads)
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache

    names = [n for n in a.recipes.split(",") if n]
    bad = [n for n in names if n not in RECIPES]
    if bad:
        raise SystemExit(f"unknown recipe {', '.join(bad)}; choose from {', '.join(RECIPES)}")
    body = load_body("anny", resolution="decimated")
    cache = MotionCache.load(a.cache)
    print(
        f"{a.batch} fixed training windows, {'VAE' if a.vae else 'plain auto-encoder'}, "
        f"{'cosine' if a.cosine else 'constant'} learning rate, one seed, {a.threads} thread(s)\n"
    )
    print(
        "| recipe | step | seconds | MPJPE (mm) | root pos (mm) | local (mm) | root (deg) | 6D pose loss | grad norm |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in names:
        run(cache, body, n, a)


if __name__ == "__main__":
    main()

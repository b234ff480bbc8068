"""Seconds per stage-1 training step on this CPU: float32 vs bf16 autocast, denormals flushed or
not, every primitive decoded at every frame vs the top-k blend.

    python benchmarks/bench_train_step.py CACHE [--presets cpu,cpu-m16] [--steps 4] [--threads 1]

One batch of 32 training windows (64 frames) is drawn once; each row times ``--steps`` steps of
``primocap.train.prior.training_step`` after two warm-up steps, from the same initial weights.
Prints a markdown table and whether the CPU has native bf16 (:func:`primocap.runtime.native_bf16`).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch


def time_steps(cfg, batch, body, norm, steps: int, bf16: bool) -> float:
    from primocap.model.prior import MotionPrior
    from primocap.train.losses import LossWeights
    from primocap.train.prior import training_step

    torch.manual_seed(0)
    model = MotionPrior(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    w = LossWeights(kl_anneal_steps=0)
    mod = body.modelled_indices
    for k in range(steps + 2):
        if k == 2:
            t0 = time.perf_counter()
        training_step(model, model, opt, batch, body, mod, norm, w, 10, 0, gen, bf16=bf16)
    return (time.perf_counter() - t0) / steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--presets", default="cpu,cpu-m16")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.model.config import Normalisation, preset
    from primocap.runtime import native_bf16
    from primocap.train.data import WindowSampler

    body = load_body("anny", resolution="decimated")
    norm = Normalisation(frames=64, canonical_heading=True)
    batch = WindowSampler(MotionCache.load(a.cache), "train", body.modelled_indices, norm, seed=0).batch(0, 32)
    print(f"native bf16: {native_bf16()}; {a.threads} thread(s), batch 32 x 64 frames, {a.steps} timed steps")
    print("| preset | blend | precision | denormals | s / step |")
    print("|---|---|---|---|---:|")
    for name in a.presets.split(","):
        base = preset(name, num_joints=len(body.modelled_indices), shape_dim=body.shape_dim)
        blends = sorted({base.blend_top_k, 0, 4} if base.num_primitives > 4 else {0})
        for k in blends:
            cfg = replace(base, blend_top_k=k)
            for bf16 in (False, True):
                for flush in (False, True):
                    torch.set_flush_denormal(flush)
                    s = time_steps(cfg, batch, body, norm, a.steps, bf16)
                    blend = "all m" if k == 0 else f"top {k}"
                    prec = "bf16" if bf16 else "fp32"
                    print(f"| {name} | {blend} | {prec} | {'flushed' if flush else 'kept'} | {s:.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""Paper Fig. 5 at small scale: one latent code (m=1, D=256) vs four primitives (m=4, D=64),
learned vs fixed segmentation, trained identically (the ``primocap train prior`` recipe), then
global and local MPJPE vs sequence duration on the held-out split.

    python benchmarks/bench_ablation.py --data CACHE --out runs/ablation [--steps 1500] [--minutes 15] [--reuse]

Prints a markdown table (rows: preset, columns: durations) and writes ``results.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

PRESETS = ("ablation-m1", "ablation-m4", "ablation-m4-fixed")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--minutes", type=float, default=None, help="wall-time cap per preset")
    ap.add_argument("--split", default="test")
    ap.add_argument("--durations", default="0.5,1,2,3,4,5,6,8")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="evaluate a preset's existing run (OUT/PRESET/best.safetensors) instead of training it",
    )
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.evaluate.prior_eval import evaluate_prior
    from primocap.model.checkpoint import load_prior
    from primocap.train.prior import TrainPriorConfig, train_prior

    body = load_body("anny", "decimated")
    cache = MotionCache.load(a.data)
    motions = [cache.motion(c) for c in cache.clip_indices(a.split)]
    durations = [float(x) for x in a.durations.split(",")]
    results = {}
    for name in PRESETS:
        run = a.out / name
        if not (a.reuse and (run / "best.safetensors").exists()):
            train_prior(
                TrainPriorConfig(
                    data=a.data,
                    out=run,
                    preset=name,
                    steps=a.steps,
                    max_minutes=a.minutes,
                    force=True,
                    threads=a.threads,
                )
            )
        model, meta = load_prior(run / "best.safetensors", body)
        results[name] = evaluate_prior(model, meta, motions, body, durations, max_windows=4)
    (a.out / "results.json").write_text(json.dumps(results, indent=1))
    for key, what in (("mpjpe_mm", "global MPJPE"), ("local_mm", "local MPJPE (ground-truth root put back)")):
        print(f"\n{what} (mm) of auto-encoding the {a.split} split; training durations are 3-5 s.\n")
        print("| preset | " + " | ".join(f"{d:g} s" for d in durations) + " |")
        print("|---|" + "---:|" * len(durations))
        for name, r in results.items():
            print(f"| {name} | " + " | ".join(f"{e:.0f}" for e in r[key]) + " |")


if __name__ == "__main__":
    main()

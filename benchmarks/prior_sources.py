"""Auto-encoding error of a motion prior on held-out styles, on clips from other mocap sources and
on a person standing still, side by side (global and local MPJPE, root position and orientation).

    python benchmarks/prior_sources.py --data CACHE [--checkpoint CKPT ...] [--durations 1,4,8]
        [--bvh ../shared/data/cmu-dev/*.bvh] [--height-ref M] [--fit-steps K] [--threads 1]

Rows: the cache's ``test`` and ``val`` splits; each ``--bvh`` clip (any mapped skeleton, read as
``primocap evaluate prior`` reads it); ``still``: the first frame of each ``--bvh`` clip (or of
the shipped sample clip) held for 4.5 s at 30 fps.
``--height-ref M``: evaluate with the windows' mean root height moved to M metres
(``Normalisation.height_ref``) whatever the checkpoint was trained with, e.g. to see what the
move does to a prior trained on absolute heights (``none``: absolute heights).
``--fit-steps K``: each window's codes fitted to its joints for K steps before decoding
(:func:`primocap.model.fit.fit_codes`): what the decoder holds, not what the encoder finds.
Default checkpoint: the shipped prior (compare others, e.g. the first shipped prior,
``git show 66b06e4:src/primocap/assets/prior_anny_v1.safetensors``, with ``--checkpoint``).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def standing_still(motion, seconds: float = 4.5, fps: float = 30.0):
    """The motion's first frame held for ``seconds`` (30 fps)."""
    n = int(round(seconds * fps)) + 1
    return replace(
        motion,
        timestamps=np.arange(n) / fps,
        rotations=np.repeat(motion.rotations[:1], n, 0),
        trans=np.repeat(motion.trans[:1], n, 0),
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True, help="motion cache (for the test and val splits)")
    ap.add_argument("--checkpoint", type=Path, nargs="*", default=None)
    ap.add_argument("--durations", default="1,4,8")
    ap.add_argument("--bvh", type=Path, nargs="*", default=[])
    ap.add_argument("--max-windows", type=int, default=8)
    ap.add_argument("--height-ref", default=None, help="metres, or 'none' (default: the checkpoint's)")
    ap.add_argument("--fit-steps", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.body.registry import load_body
    from primocap.data.load import load_motion_any
    from primocap.data.prepare import MotionCache
    from primocap.evaluate.prior_eval import evaluate_prior
    from primocap.model.checkpoint import load_prior
    from primocap.model.shipped import ASSETS, shipped_prior_path

    body = load_body("anny", "decimated")
    cache = MotionCache.load(a.data)
    sets = {s: [cache.motion(c) for c in cache.clip_indices(s)] for s in ("test", "val")}
    clips = [load_motion_any(p, body) for p in a.bvh]
    for p, m in zip(a.bvh, clips):
        sets[p.name] = [m]
    still_src = clips or [load_motion_any(ASSETS / "samples" / "01_03.bvh", body)]
    sets["still"] = [standing_still(m) for m in still_src]
    durations = [float(x) for x in a.durations.split(",")]
    ckpts = a.checkpoint or [shipped_prior_path()]
    fitted = f", codes fitted for {a.fit_steps} steps" if a.fit_steps else ""
    print(f"MPJPE global / local (mm), root position (mm) / orientation (deg), mean over windows{fitted}\n")
    print("| prior | motions | " + " | ".join(f"{d:g} s" for d in durations) + " |")
    print("|---|---|" + "---:|" * len(durations))
    for ck in ckpts:
        model, meta = load_prior(ck, body)
        if a.height_ref is not None:
            meta["normalisation"]["height_ref"] = None if a.height_ref.lower() == "none" else float(a.height_ref)
        for name, motions in sets.items():
            r = evaluate_prior(model, meta, motions, body, durations, a.max_windows, a.fit_steps)
            cells = [
                f"{g:.0f} / {lo:.0f} ({rp:.0f} / {rd:.1f})"
                for g, lo, rp, rd in zip(r["mpjpe_mm"], r["local_mm"], r["root_mm"], r["root_deg"])
            ]
            print(f"| {Path(ck).name} | {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

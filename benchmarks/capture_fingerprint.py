"""A fingerprint of what capture computes, to show that a change of code leaves it exactly as it was.

    python benchmarks/capture_fingerprint.py [--threads 1]

Captures 1.5 s of the shipped sample clip (300 points per frame at 10 fps) with the shipped models
under two small settings (every stage with short probes; the latent fit alone without the
front/back probe) and prints, per case, the SHA-256 of the output rotations, translations and
per-step Chamfer history. Run it on two commits (e.g. in a ``git worktree``, with
``PYTHONPATH=WORKTREE/src``): equal digests mean bit-identical captures.
"""

from __future__ import annotations

import argparse
import hashlib

import numpy as np
import torch

CASES = {
    "all stages": dict(iters=12, refine_iters=10, flip_probe_iters=4, unfold_probe_iters=2),
    "latent fit, no probe": dict(iters=5, refine_iters=0, flip_probe_iters=0),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from _shipped import looped_sample, shipped_models

    from primocap.capture.capture import CaptureSettings, capture, output_timestamps
    from primocap.data.synth import SynthSettings, synthesize

    body, body_full, prior, enc, norm = shipped_models()
    seq, _ = synthesize(looped_sample(body_full, 1.5), body_full, SynthSettings(points=300, fps=10, duration=1.5))
    print("| case | SHA-256 of rotations, translations, history (first 16 hex) | Chamfer (mm) |")
    print("|---|---|---:|")
    for name, kw in CASES.items():
        r = capture(
            seq, prior, enc, norm, body, body_full, CaptureSettings(**kw), output_timestamps(seq, 30.0, None), False
        )
        h = hashlib.sha256()
        for x in (r.rotations, r.trans, np.array(sum(r.history, []))):
            h.update(np.ascontiguousarray(x).tobytes())
        print(f"| {name} | {h.hexdigest()[:16]} | {r.chamfer_mm:.3f} |")


if __name__ == "__main__":
    main()

"""The encoder alone's height read (``shape_candidates`` 9, no fit) on people of other heights.

    python benchmarks/diag_height_read.py [--bvh FILE] [--starts 4,8,12] [--held 0,300,900] [--encoder CKPT --prior CKPT]

The motion (default: the shipped sample clip) played by a person of 0.2 and 0.8 of the body
model's height range (Anny: about 1.34 and 1.93 m), 1000 points at 10 fps: for each 4 s window
from ``--starts`` seconds, and for each frame of ``--held`` held still for 4.5 s, the read body's
height error, cm.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bvh", default=None, help="motion file (default: the shipped sample clip)")
    ap.add_argument("--starts", default="4,8,12,16,20,24,28,32")
    ap.add_argument("--held", default="0,300,900", help="frames held still for 4.5 s")
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--prior", default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.capture.capture import CaptureSettings
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.models import load_models
    from primocap.model.shipped import ASSETS

    m = load_models(a.prior, a.encoder)
    base = load_motion_any(a.bvh or ASSETS / "samples" / "01_03.bvh", m.body_full)
    s = CaptureSettings(iters=0, refine_iters=0, shape_candidates=9)
    cases = [(f"window from {x} s", base, float(x)) for x in a.starts.split(",") if x]
    windows = len(cases)
    T = 135
    for k in (int(x) for x in a.held.split(",") if x):
        held = replace(
            base,
            timestamps=np.arange(T) / 30.0,
            rotations=np.repeat(base.rotations[k : k + 1], T, 0),
            trans=np.repeat(base.trans[k : k + 1], T, 0),
        )
        cases.append((f"frame {k} held still", held, 0.0))
    print("| case | height error at u = 0.2 (cm) | at u = 0.8 (cm) |")
    print("|---|---:|---:|")
    errs = []
    for name, motion, start in cases:
        row = []
        for u in (0.2, 0.8):
            truth = m.body_full.height_shape(u)
            mo = replace(motion, shape=truth.numpy())
            seq, gt = synthesize(mo, m.body_full, SynthSettings(points=1000, fps=10, start=start, duration=4.0, seed=0))
            r = m.capture(seq, s, gt["timestamps"], progress=False)
            with torch.no_grad():
                got, want = m.body_full.height(torch.stack([torch.as_tensor(r.shape), truth]))
            row.append(100 * float(got - want))
        errs.append(row)
        print(f"| {name} | {row[0]:+.0f} | {row[1]:+.0f} |", flush=True)
    w = np.abs(np.array(errs[:windows]))
    if windows:
        print(f"| windows, mean of the absolute errors | {w[:, 0].mean():.1f} | {w[:, 1].mean():.1f} |")


if __name__ == "__main__":
    main()

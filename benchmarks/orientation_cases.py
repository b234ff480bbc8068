"""Does capture face the body the right way? Clips from other mocap sources, moving and held still.

    python benchmarks/orientation_cases.py [--encoder CKPT --prior CKPT] [--bvh FILES] [--settings JSON] [--threads 1]

For each clip (default: the CMU dev clips beside the repository and the shipped sample), its
first 4 s and its first frame held for 4.5 s are synthesized at 1000 points / 10 fps and captured
with the default settings (``--settings``: CaptureSettings overrides, JSON); prints Chamfer and per-vertex error (mm), the mean root-orientation
error (degrees) and the orientation margin of the kept start.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--prior", default=None)
    ap.add_argument("--bvh", nargs="*", default=None)
    ap.add_argument("--settings", default="{}", help="CaptureSettings overrides, JSON")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.benchmark import score
    from primocap.evaluate.models import load_models
    from primocap.model.shipped import ASSETS

    m = load_models(a.prior, a.encoder)
    dev = Path(__file__).resolve().parents[2] / "shared" / "data" / "cmu-dev"
    clips = a.bvh if a.bvh is not None else [*sorted(dev.glob("*.bvh")), ASSETS / "samples" / "01_03.bvh"]
    print("| clip | Chamfer (mm) | per-vertex (mm) | root orientation (deg) | margin |")
    print("|---|---:|---:|---:|---:|")
    for path in clips:
        mo = load_motion_any(Path(path), m.body_full)
        T = int(4.5 * 30)
        still = replace(
            mo,
            timestamps=np.arange(T) / 30.0,
            rotations=np.repeat(mo.rotations[:1], T, 0),
            trans=np.repeat(mo.trans[:1], T, 0),
        )
        for kind, motion in (("first 4 s", mo), ("held still", still)):
            seq, gt = synthesize(motion, m.body_full, SynthSettings(points=1000, fps=10, duration=4.0, seed=0))
            r = capture(
                seq,
                m.prior,
                m.encoder,
                m.norm,
                m.body,
                m.body_full,
                CaptureSettings(**json.loads(a.settings)),
                gt["timestamps"],
                progress=False,
            )
            sc = score({"rotations": r.rotations, "trans": r.trans, "shape": r.shape}, gt, m.body_full)
            print(
                f"| {Path(path).stem} {kind} | {sc['chamfer_mm']:.1f} | {sc['vertex_error_mm']:.0f} | "
                f"{sc['root_deg']:.0f} | {np.nanmin(r.orientation_margin):.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()

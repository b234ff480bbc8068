"""Where `primocap demo`'s error is, frame by frame (the demo's input: the shipped sample clip).

    python benchmarks/diag_demo.py [--settings '{"window_s": 2.0, "overlap_s": 0.5}'] [--split 2.7] [--encoder CKPT --prior CKPT]

Synthesizes the demo's input (its points, fps, views and duration, seed 0), captures it with the
shipped models (``--settings``: CaptureSettings overrides, as JSON) and prints the per-vertex
error against the 30-fps truth (mm) overall and before and after ``--split`` seconds; then, per
input frame, the Chamfer (mm) of the fitted body and of the true body to the input points: where
the fit is far above the truth, it is in a local minimum.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--settings", default="{}", help="CaptureSettings overrides (JSON)")
    ap.add_argument("--split", type=float, default=2.7, help="seconds: the error before and after")
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--prior", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    from primocap.capture.capture import CaptureSettings
    from primocap.cli import DemoCmd
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.demo import SAMPLE_CLIP
    from primocap.evaluate.metrics import vertex_error_mm
    from primocap.evaluate.models import load_models
    from primocap.geometry.chamfer import chamfer_distance
    from primocap.model.shipped import ASSETS

    demo = {f.name: f.default for f in dataclasses.fields(DemoCmd) if f.default is not dataclasses.MISSING}
    models = load_models(a.prior, a.encoder)
    motion = load_motion_any(ASSETS / "samples" / SAMPLE_CLIP, models.body_full)
    synth = SynthSettings(demo["points"], demo["fps"], 0.0, demo["duration"], views=demo["views"], seed=0)
    seq, gt = synthesize(motion, models.body_full, synth)
    res = models.capture(seq, CaptureSettings(**json.loads(a.settings)), gt["timestamps"], progress=False)
    with torch.no_grad():
        V = models.body_full(
            torch.as_tensor(res.shape)[None], torch.as_tensor(res.rotations), torch.as_tensor(res.trans)
        ).vertices
    gt_v = torch.as_tensor(gt["vertices"], dtype=torch.float32)
    e = vertex_error_mm(V, gt_v, per_frame=True)
    early = gt["timestamps"] < a.split
    print(
        f"per-vertex {e.mean():.1f} mm (t < {a.split:g} s: {e[early].mean():.1f}, after: {e[~early].mean():.1f}); "
        f"capture {res.seconds:.0f} s"
    )
    for a0, b0, gain in res.patches if res.patches is not None else []:
        print(f"patch [{a0:.2f}, {b0:.2f}] s kept: fitted Chamfer of its frames {100 * gain:.0f} % lower")
    near = [int(np.argmin(np.abs(gt["timestamps"] - t))) for t in seq.timestamps]

    def per_frame(verts):
        return [
            float(chamfer_distance([torch.as_tensor(p)], verts[i : i + 1])) * 1000 for p, i in zip(seq.points, near)
        ]

    print("| t (s) | Chamfer, fitted body (mm) | Chamfer, true body (mm) |")
    print("|---:|---:|---:|")
    for t, f, g in zip(seq.timestamps, per_frame(V), per_frame(gt_v)):
        print(f"| {t:.1f} | {f:.1f} | {g:.1f} |")


if __name__ == "__main__":
    main()

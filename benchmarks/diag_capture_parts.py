"""Where a capture's per-vertex error is: the mean error per body part on validation clips.

    python benchmarks/diag_capture_parts.py --data CACHE [--clips guide_happy,bow_happy] [--points 1000 --fps 10]

Captures 4 s of each named validation clip (a substring of its file name) with the shipped
models and default settings, and prints the per-vertex error (mm) of the full body against the
30-fps ground truth, overall and per part (each vertex goes to the joint with its largest
skinning weight; parts: torso, head, arm, forearm, hands, leg), and the per-frame mean at every
10th output frame.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

PARTS = ("torso", "head", "arm", "forearm", "hands", "leg")


def part_of(joint: str) -> str:
    if any(s in joint for s in ("Hand", "Thumb", "Finger")):
        return "hands"
    if "Head" in joint or "Neck" in joint:
        return "head"
    if "ForeArm" in joint:
        return "forearm"
    if "Arm" in joint or "Shoulder" in joint:
        return "arm"
    if any(s in joint for s in ("Leg", "Foot", "Toe")):
        return "leg"
    return "torso"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--clips", default="guide_happy,bow_happy")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--fps", type=float, default=10.0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    from _shipped import clips_named, shipped_models

    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.prepare import MotionCache
    from primocap.data.synth import SynthSettings, synthesize

    body, body_full, prior, enc, norm = shipped_models()
    cache = MotionCache.load(a.data)
    idx, w = body_full.skinning()
    dominant = idx[torch.arange(len(idx)), w.argmax(1)]
    parts = np.array([part_of(body_full.joint_names[int(j)]) for j in dominant])
    print("| clip | all | " + " | ".join(PARTS) + " |")
    print("|---|---:|" + "---:|" * len(PARTS))
    for c in clips_named(cache, "val", a.clips):
        name = cache.clips[c]["name"]
        m = cache.motion(c)
        seq, gt = synthesize(m, body_full, SynthSettings(points=a.points, fps=a.fps, duration=min(4.0, m.duration - 0.05)))
        r = capture(seq, prior, enc, norm, body, body_full, CaptureSettings(), gt["timestamps"], progress=False)
        with torch.no_grad():
            V = body_full(torch.as_tensor(r.shape)[None], torch.as_tensor(r.rotations), torch.as_tensor(r.trans)).vertices
            G = body_full(torch.as_tensor(gt["shape"]).float()[None], torch.as_tensor(gt["rotations"]).float(),
                          torch.as_tensor(gt["trans"]).float()).vertices  # fmt: skip
        e = (V - G).norm(dim=-1).numpy() * 1000  # (T, V) mm
        print(f"| {name} | {e.mean():.0f} | " + " | ".join(f"{e[:, parts == p].mean():.0f}" for p in PARTS) + " |")
        print(f"|   per-frame mean, every 10th frame: {' '.join(f'{x:.0f}' for x in e.mean(1)[::10])} |", flush=True)


if __name__ == "__main__":
    main()

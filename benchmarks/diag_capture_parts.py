"""Where a capture's per-vertex error is: the mean error per body part on validation clips.

    python benchmarks/diag_capture_parts.py --data CACHE [--clips guide_happy,bow_happy] [--split val]
        [--bvh FILE ...] [--points 1000 --fps 10] [--settings '{"refine_iters": 0}'] [--frames] [--encoder CKPT --prior CKPT]

Captures 4 s of each named clip of ``--split`` (a substring of its file name; the test split for
diagnosis only, never for choices) and of each ``--bvh`` file, with the shipped models and
default settings (``--settings``: CaptureSettings overrides, JSON), and prints the per-vertex
error (mm) of the full body against the 30-fps ground truth, overall and per part (each vertex
goes to the joint with its largest skinning weight; parts: torso, head, arm, forearm, hands,
leg), and the per-frame mean at every 10th output frame. ``--frames`` adds, per input frame, the
per-vertex error and the Chamfer (input points to mesh vertices, the fit's weighting) of the
fit and of the ground truth: where the fit is wrong and whether Chamfer can see it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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
    ap.add_argument("--split", default="val")
    ap.add_argument("--bvh", nargs="*", default=[], help="BVH files (retargeted onto the body) to capture too")
    ap.add_argument("--settings", default="{}", help="CaptureSettings overrides (JSON)")
    ap.add_argument(
        "--frames", action="store_true", help="per input frame: per-vertex error, Chamfer of fit and ground truth"
    )
    ap.add_argument("--encoder", default=None, help="point-cloud encoder checkpoint (default: the shipped one)")
    ap.add_argument("--prior", default=None, help="prior checkpoint the encoder maps into (default: the shipped one)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from _shipped import clips_named, nearest_frames, shipped_models

    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.load import load_motion_any
    from primocap.data.prepare import MotionCache
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.metrics import chamfer_distance

    body, body_full, prior, enc, norm = shipped_models(a.encoder, a.prior)
    cache = MotionCache.load(a.data)
    idx, w = body_full.skinning()
    dominant = idx[torch.arange(len(idx)), w.argmax(1)]
    parts = np.array([part_of(body_full.joint_names[int(j)]) for j in dominant])
    print("| clip | all | " + " | ".join(PARTS) + " |")
    print("|---|---:|" + "---:|" * len(PARTS))
    settings = CaptureSettings(**json.loads(a.settings))
    motions = [
        (cache.clips[c]["name"], cache.motion(c)) for c in (clips_named(cache, a.split, a.clips) if a.clips else [])
    ]
    motions += [(Path(f).name, load_motion_any(Path(f), body_full)) for f in a.bvh]
    if not motions:
        raise SystemExit("nothing to capture: name --clips or --bvh files")
    for name, m in motions:
        seq, gt = synthesize(
            m, body_full, SynthSettings(points=a.points, fps=a.fps, duration=min(4.0, m.duration - 0.05))
        )
        r = capture(seq, prior, enc, norm, body, body_full, settings, gt["timestamps"], progress=False)
        with torch.no_grad():
            V = body_full(
                torch.as_tensor(r.shape)[None], torch.as_tensor(r.rotations), torch.as_tensor(r.trans)
            ).vertices
            G = body_full(
                torch.as_tensor(gt["shape"]).float()[None],
                torch.as_tensor(gt["rotations"]).float(),
                torch.as_tensor(gt["trans"]).float(),
            ).vertices
        e = (V - G).norm(dim=-1).numpy() * 1000  # (T, V) mm
        print(f"| {name} | {e.mean():.0f} | " + " | ".join(f"{e[:, parts == p].mean():.0f}" for p in PARTS) + " |")
        print(f"|   per-frame mean, every 10th frame: {' '.join(f'{x:.0f}' for x in e.mean(1)[::10])} |", flush=True)
        if a.frames:
            k = nearest_frames(gt["timestamps"], seq.timestamps)  # output frames at the input times
            P = [torch.as_tensor(p).float() for p in seq.points]
            w = settings.points_weight
            cf = chamfer_distance(P, list(V[k]), reduction="none", points_weight=w).numpy() * 1000
            cg = chamfer_distance(P, list(G[k]), reduction="none", points_weight=w).numpy() * 1000
            print(f"|   per input frame, per-vertex: {' '.join(f'{x:.0f}' for x in e[k].mean(1))} |")
            print(f"|   per input frame, Chamfer of the fit: {' '.join(f'{x:.0f}' for x in cf)} |")
            print(f"|   per input frame, Chamfer of the ground truth: {' '.join(f'{x:.0f}' for x in cg)} |", flush=True)


if __name__ == "__main__":
    main()

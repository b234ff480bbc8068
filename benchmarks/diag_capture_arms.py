"""Where a capture's arms are, frame by frame, against the ground truth (validation clips).

    python benchmarks/diag_capture_arms.py --data CACHE --clip bye_happy [--settings '{"unfold": false}'] [--encoder CKPT]

Captures 4 s of the named validation clip at 1000 pts / 10 fps (``--settings``: CaptureSettings
overrides) and prints, every 8th input frame, the position error (mm) of the shoulder, elbow
and wrist joints of each arm, and how many input points lie more than 5 cm from the fitted
and from the true surface; then, for three frames, how far the fitted and the true right-hand
vertices are from the input points.
"""

from __future__ import annotations

import argparse
import json

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--clip", required=True, help="substring of the validation clip's file name")
    ap.add_argument("--settings", default="{}", help="CaptureSettings overrides (JSON)")
    ap.add_argument("--encoder", default=None, help="point-cloud encoder checkpoint (default: the shipped one)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from _shipped import clips_named, nearest_frames, shipped_models
    from scipy.spatial import cKDTree

    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.prepare import MotionCache
    from primocap.data.synth import SynthSettings, synthesize

    body, body_full, prior, enc, norm = shipped_models(a.encoder)
    cache = MotionCache.load(a.data)
    m = cache.motion(clips_named(cache, "val", a.clip)[0])
    seq, gt = synthesize(m, body_full, SynthSettings(points=1000, fps=10, duration=min(4.0, m.duration - 0.05)))
    r = capture(
        seq,
        prior,
        enc,
        norm,
        body,
        body_full,
        CaptureSettings(**json.loads(a.settings)),
        seq.timestamps,
        progress=False,
    )
    gi = nearest_frames(gt["timestamps"], seq.timestamps)
    with torch.no_grad():
        f = body_full(torch.as_tensor(r.shape)[None], torch.as_tensor(r.rotations), torch.as_tensor(r.trans))
        g = body_full(
            torch.as_tensor(gt["shape"]).float()[None],
            torch.as_tensor(gt["rotations"][gi]).float(),
            torch.as_tensor(gt["trans"][gi]).float(),
        )
    names = body_full.joint_names
    arm = [names.index(n) for n in ("LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand")]
    print(f"per-vertex error at the input frames: {float((f.vertices - g.vertices).norm(dim=-1).mean()) * 1000:.0f} mm")
    print(
        "| frame | L shoulder | L elbow | L wrist | R shoulder | R elbow | R wrist | points > 5 cm from fit | from truth |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for k in range(0, seq.num_frames, 8):
        je = (f.joints[k, arm] - g.joints[k, arm]).norm(dim=-1) * 1000
        P = seq.points[k]
        d_fit, _ = cKDTree(f.vertices[k].numpy()).query(P)
        d_gt, _ = cKDTree(g.vertices[k].numpy()).query(P)
        print(
            f"| {k} | "
            + " | ".join(f"{x:.0f}" for x in je)
            + f" | {int((d_fit > 0.05).sum())} | {int((d_gt > 0.05).sum())} |"
        )
    idx, w = body_full.skinning()
    dom = idx[torch.arange(len(idx)), w.argmax(1)]
    right_hand = torch.tensor([any(s in names[int(j)] for s in ("RightHand", "RFinger", "RThumb")) for j in dom])
    for k in (16, 24, 32):
        if k >= seq.num_frames:
            continue
        tree = cKDTree(seq.points[k])
        d_fit, _ = tree.query(f.vertices[k, right_hand].numpy())
        d_gt, _ = tree.query(g.vertices[k, right_hand].numpy())
        print(
            f"frame {k}: right-hand vertices to the input points, fit {d_fit.mean() * 1000:.0f} mm, truth {d_gt.mean() * 1000:.0f} mm"
        )


if __name__ == "__main__":
    main()

"""Capture settings compared on validation clips (the split used for tuning; never the test split).

    python benchmarks/capture_val.py --data CACHE [--clips 3 | --names a,b] [--split val] [--encoder CKPT [--prior CKPT]] [--shapes SPEC] [--configs '{"paper": {"iters": 120, "refine_iters": 0}, "default": {}}']
    python benchmarks/capture_val.py --bvh src/primocap/assets/samples/01_03.bvh --bvh-starts 4,8,12,16,20,24,28,32 [...]

For each named set of :class:`primocap.capture.capture.CaptureSettings` overrides, captures
4 s of ``--clips`` validation motions (evenly spaced through the split) synthesized at
1000 pts / 10 fps and 100 pts / 5 fps, and prints the mean Chamfer, per-vertex and
area-weighted per-vertex errors against the 30-fps ground truth (mm), the root-orientation
error (degrees) and seconds per sequence, overall and per cell. ``--perframe`` adds the perframe-slerp baseline.

``--bvh`` adds (or, without ``--data``, uses only) 4 s windows of BVH files from other skeletons,
starting at each of ``--bvh-starts`` seconds: the shipped sample's windows after its first 4 s
(the demo's) are neither the demo's nor BENCH's, which uses the first 4 s of two other CMU-style
clips.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None, help="the prepared cache whose --split clips are captured")
    ap.add_argument("--bvh", nargs="*", default=[], help="BVH files (other skeletons) whose windows are captured too")
    ap.add_argument("--bvh-starts", default="4,8,12,16,20,24,28,32", help="seconds where the BVH windows start")
    ap.add_argument("--clips", type=int, default=3)
    ap.add_argument("--configs", default='{"paper": {"iters": 120, "refine_iters": 0}, "default": {}}')
    ap.add_argument("--perframe", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--per-clip", action="store_true", help="also print one row per clip and cell")
    ap.add_argument(
        "--split", default="val", help="split of the clips (val; other splits for diagnosis only, never for choices)"
    )
    ap.add_argument(
        "--names", default=None, help="comma-separated substrings of clip names (instead of --clips evenly spaced)"
    )
    ap.add_argument("--encoder", default=None, help="point-cloud encoder checkpoint (default: the shipped one)")
    ap.add_argument("--prior", default=None, help="prior checkpoint the encoder maps into (default: the shipped one)")
    ap.add_argument("--start", type=float, default=0.0, help="seconds into each clip where its window starts")
    ap.add_argument("--cells", default="1000x10,100x5", help="points x fps cells")
    ap.add_argument(
        "--shapes", default=None, help="body shape of the inputs (SynthSettings.shape, e.g. weight=0.95,height=0.05)"
    )
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    import roma
    from _shipped import clips_named, shipped_models

    from primocap.capture.capture import CaptureSettings, capture
    from primocap.capture.perframe import fit_perframe
    from primocap.data.load import load_motion_any
    from primocap.data.prepare import MotionCache
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.benchmark import score
    from primocap.model.shipped import asset_path
    from primocap.train.pose_vae import load_pose_vae

    cells = [(int(c.split("x")[0]), float(c.split("x")[1])) for c in a.cells.split(",")]
    body, body_full, prior, enc, norm = shipped_models(a.encoder, a.prior)
    if a.data is None and not a.bvh:
        raise SystemExit("give --data CACHE, --bvh FILE ..., or both")
    motions = []  # (motion, start seconds)
    if a.data is not None:
        cache = MotionCache.load(a.data)
        if a.names:
            picked = clips_named(cache, a.split, a.names)
        else:
            ids = cache.clip_indices(a.split)
            picked = [ids[int(k)] for k in np.linspace(0, len(ids) - 1, a.clips).round()]
        motions += [(cache.motion(c), a.start) for c in picked]
    for path in a.bvh:
        m = load_motion_any(path, body_full)
        for start in (float(x) for x in a.bvh_starts.split(",")):
            if start + 4.0 > m.duration - 0.05:
                raise SystemExit(f"{path}: a 4 s window from {start:g} s passes its end ({m.duration:.2f} s)")
            motions.append((m, start))
    runs = {
        name: (
            lambda seq, t, kw=kw: capture(
                seq, prior, enc, norm, body, body_full, CaptureSettings(**kw), t, progress=False
            )
        )
        for name, kw in json.loads(a.configs).items()
    }
    if a.perframe:
        pv, _ = load_pose_vae(asset_path("pose_vae_anny.safetensors"), body)
        runs["perframe-slerp"] = lambda seq, t: fit_perframe(seq, pv, body, body_full, t, iters=120)
    print("| run | Chamfer (mm) | per-vertex (mm) | area-weighted (mm) | root orientation (deg) | seconds |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, run in runs.items():
        rows = []
        for m, start in motions:
            for p, f in cells:
                seq, gt = synthesize(
                    m,
                    body_full,
                    SynthSettings(
                        points=p,
                        fps=f,
                        start=start,
                        duration=min(4.0, m.duration - 0.05 - start),
                        shape=a.shapes,
                    ),
                )
                r = run(seq, gt["timestamps"])
                r = (
                    r
                    if isinstance(r, dict)
                    else {
                        "rotations": r.rotations,
                        "trans": r.trans,
                        "shape": r.shape,
                        "seconds": r.seconds,
                        "margin": r.orientation_margin_min,
                        "patches": r.patches,
                    }
                )
                sc = score(r, gt, body_full)
                rot = roma.rotmat_geodesic_distance(
                    torch.as_tensor(r["rotations"][:, 0]).float(), torch.as_tensor(gt["rotations"][:, 0]).float()
                )
                rows.append(
                    (
                        sc["chamfer_mm"],
                        sc["vertex_error_mm"],
                        sc["vertex_error_area_mm"],
                        float(rot.mean()) * 57.2958,
                        r["seconds"],
                    )
                )
                if a.per_clip:
                    margin = r.get("margin")
                    print(
                        f"| {name} {m.source.rsplit('/', 1)[-1][:28]}"
                        + (f" from {start:g} s" if start else "")
                        + f" {p}/{f:g} | "
                        + " | ".join(f"{v:.1f}" for v in rows[-1])
                        + ("" if margin is None else f" | margin {margin:.2f}")
                        + "".join(f" | patch {a0:.1f}-{b0:.1f} s {100 * g:.0f} %" for a0, b0, g in r.get("patches", []))
                        + " |",
                        flush=True,
                    )
        c = np.mean(rows, axis=0)
        print(f"| {name} | {c[0]:.1f} | {c[1]:.0f} | {c[2]:.0f} | {c[3]:.0f} | {c[4]:.1f} |", flush=True)
        if len(cells) > 1:  # rows run clip by clip, cell by cell
            for k, (p, f) in enumerate(cells):
                c = np.mean(rows[k :: len(cells)], axis=0)
                print(
                    f"| {name} at {p}/{f:g} | {c[0]:.1f} | {c[1]:.1f} | {c[2]:.1f} | {c[3]:.0f} | {c[4]:.1f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()

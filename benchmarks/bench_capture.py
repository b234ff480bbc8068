"""Capture cost vs sequence length (linear growth through windowing), and peak memory.

    python benchmarks/bench_capture.py [--lengths 4,16,64] [--points 1000] [--fps 10] [--threads 2] [--settings '{"match_every": 1}']

Synthesizes a sequence of each length from the shipped sample clip (looped by time-warping
when the clip is shorter), captures it with the shipped models and the default capture
settings (``--settings``: overrides, as JSON) on CPU and prints a markdown table: seconds,
seconds per 4 s of input, peak resident memory (MB).
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lengths", default="4,16,64")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--settings", default="{}", help="CaptureSettings overrides, as JSON")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from _shipped import looped_sample, shipped_models

    from primocap.capture.capture import CaptureSettings, capture, output_timestamps
    from primocap.data.synth import SynthSettings, synthesize

    body, body_full, prior, enc, norm = shipped_models()
    settings = CaptureSettings(**json.loads(a.settings))
    rows = []
    for L in [float(x) for x in a.lengths.split(",")]:
        long = looped_sample(body_full, L)
        seq, _ = synthesize(long, body_full, SynthSettings(points=a.points, fps=a.fps, duration=L, seed=0))
        t0 = time.time()
        res = capture(
            seq,
            prior,
            enc,
            norm,
            body,
            body_full,
            settings,
            output_timestamps(seq, 30.0, None),
            progress=False,
        )
        dt = time.time() - t0
        rows.append((L, seq.num_frames, len(res.window_starts), dt, dt / (L / 4), res.chamfer_mm))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"capture on CPU ({a.threads} threads), {a.points} points/frame at {a.fps:g} fps, settings {a.settings}")
    print("| input length (s) | frames | windows | seconds | seconds per 4 s | Chamfer to input (mm) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]:.0f} | {r[1]} | {r[2]} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f} |")
    print(f"peak resident memory: {peak:.0f} MB")


if __name__ == "__main__":
    main()

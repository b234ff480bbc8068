"""Peak memory of capturing a long, dense sequence (window by window).

    python benchmarks/bench_memory.py [--minutes 10] [--fps 30] [--points 10000] [--iters 2 --refine-iters 2]

Builds a ``--minutes`` long sequence of ``--points`` points per frame at ``--fps`` from the shipped
sample clip (looped back and forth), captures it with the shipped models on CPU and prints the
input size, the peak resident memory before and after capture, the number of windows and the
wall time. Memory does not depend on the iteration count (every window is fitted and released
in turn), so the default runs 2 + 2 iterations per window to keep the benchmark short; the
time column therefore is not a capture-speed figure (see bench_capture.py for that).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--iters", type=int, default=2)
    ap.add_argument("--refine-iters", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from _shipped import looped_sample, shipped_models

    from primocap.capture.capture import CaptureSettings, capture, output_timestamps
    from primocap.geometry.sampling import sample_surface
    from primocap.io.pointclouds import sequence_from_arrays

    body, body_full, prior, enc, norm = shipped_models()
    L = a.minutes * 60
    long = looped_sample(body, L)
    t_in = np.arange(int(L * a.fps)) / a.fps
    m = long.interpolate(t_in)
    g = torch.Generator().manual_seed(0)
    t0 = time.time()
    clouds = []
    with torch.no_grad():
        for s in range(0, len(t_in), 64):
            V = body(torch.as_tensor(m.shape)[None], torch.as_tensor(m.rotations[s : s + 64]), torch.as_tensor(m.trans[s : s + 64])).vertices
            clouds += [p.numpy() for p in sample_surface(V, body.faces(), a.points, generator=g)]
    seq = sequence_from_arrays(clouds, t_in, source="bench_memory")
    del clouds
    input_mb = sum(p.nbytes for p in seq.points) / 2**20
    before = peak_mb()
    print(f"built {seq.num_frames} frames x {a.points} points ({input_mb:.0f} MB of points) in {time.time() - t0:.0f} s", flush=True)
    t0 = time.time()
    res = capture(seq, prior, enc, norm, body, body_full, CaptureSettings(iters=a.iters, refine_iters=a.refine_iters),
                  output_timestamps(seq, 30.0, None), progress=True)  # fmt: skip
    dt = time.time() - t0
    after = peak_mb()
    print(f"capture: {len(res.window_starts)} windows, {len(res.timestamps)} output frames, {dt:.0f} s "
          f"({a.iters} + {a.refine_iters} iterations per window, {a.threads} thread)")  # fmt: skip
    print("| input | points in memory (MB) | peak RSS before capture (MB) | peak RSS after capture (MB) | added by capture (MB) |")
    print("|---|---:|---:|---:|---:|")
    print(f"| {a.minutes:g} min, {a.fps:g} fps, {a.points} pts/frame | {input_mb:.0f} | {before:.0f} | {after:.0f} | {after - before:.0f} |")


if __name__ == "__main__":
    main()

"""Peak memory of capturing a long, dense sequence from a file (streamed, window by window).

    python benchmarks/bench_memory.py [--minutes 10] [--fps 30] [--points 10000] [--iters 2 --refine-iters 2]
                                      [--input SEQ.npz] [--eager] [--no-trim] [--keep FILE]

Writes a ``--minutes`` long sequence of ``--points`` points per frame at ``--fps`` (the shipped
sample clip looped back and forth) to an uncompressed ``.npz`` in a child process, so this
process never holds it; then reads it as ``primocap capture`` does (``read_sequence(...,
stream=True)``), captures it with the shipped models on CPU and prints the input size, the
peak resident memory (RSS) before and after capture, the resident memory at every 10th
window, the number of windows and the wall time. ``--eager`` reads the whole input into
memory instead (the old behaviour), for comparison; ``--no-trim`` skips handing freed memory
back to the OS after each window (``capture.return_freed_memory``), to show the growth it stops.

Memory does not depend on the iteration count (every window is fitted and released in turn),
so the default runs 2 + 2 iterations per window to keep the benchmark short; the time column
therefore is not a capture-speed figure (see bench_capture.py for that).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def rss_mb() -> float:
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # not Linux
        return float("nan")


def build(path: Path, minutes: float, fps: float, points: int) -> None:
    """Write the looped sample clip as an uncompressed npz sequence (child process)."""
    from _shipped import looped_sample

    from primocap.body.registry import load_body
    from primocap.geometry.sampling import sample_surface

    body = load_body("anny", "decimated")
    L = minutes * 60
    t_in = np.arange(int(L * fps)) / fps
    m = looped_sample(body, L).interpolate(t_in)
    out = np.empty((len(t_in) * points, 3), np.float32)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for s in range(0, len(t_in), 64):
            V = body(
                torch.as_tensor(m.shape)[None],
                torch.as_tensor(m.rotations[s : s + 64]),
                torch.as_tensor(m.trans[s : s + 64]),
            ).vertices
            out[s * points : (s + len(V)) * points] = torch.cat(
                sample_surface(V, body.faces(), points, generator=g)
            ).numpy()
    np.savez(path, points=out, lengths=np.full(len(t_in), points, np.int64), timestamps=t_in)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--iters", type=int, default=2)
    ap.add_argument("--refine-iters", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--input", type=Path, help="an existing .npz sequence (default: build one)")
    ap.add_argument("--keep", type=Path, help="build the sequence into this file and keep it")
    ap.add_argument("--eager", action="store_true", help="read the whole input into memory")
    ap.add_argument("--no-trim", action="store_true", help="do not hand freed memory back after each window")
    ap.add_argument("--build", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sys.path.insert(0, str(Path(__file__).parent))
    if a.build is not None:
        build(a.build, a.minutes, a.fps, a.points)
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = a.input
        if path is None:
            path = a.keep or Path(tmp) / "long.npz"
            t0 = time.time()
            subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--build",
                    str(path),
                    "--minutes",
                    str(a.minutes),
                    "--fps",
                    str(a.fps),
                    "--points",
                    str(a.points),
                    "--threads",
                    str(a.threads),
                ],
                check=True,
            )
            print(f"built {path} ({path.stat().st_size / 2**20:.0f} MB) in {time.time() - t0:.0f} s", flush=True)
        run(path, a)


def run(path: Path, a) -> None:
    from _shipped import shipped_models

    import primocap.capture.capture as C
    from primocap.io.pointclouds import read_sequence

    body, body_full, prior, enc, norm = shipped_models()
    seq = read_sequence(path, stream=not a.eager)
    before, rss_before = peak_mb(), rss_mb()
    trace, count = [], [0]
    release = C.WindowFit.release

    def traced_release(fit):  # sample resident memory as each window is done
        release(fit)
        count[0] += 1
        if count[0] % 10 == 0:
            trace.append((count[0], rss_mb()))

    C.WindowFit.release = traced_release
    if a.no_trim:
        C.return_freed_memory = lambda: None
    t0 = time.time()
    res = C.capture(
        seq,
        prior,
        enc,
        norm,
        body,
        body_full,
        C.CaptureSettings(iters=a.iters, refine_iters=a.refine_iters),
        C.output_timestamps(seq, 30.0, None),
        progress=True,
    )
    dt = time.time() - t0
    after = peak_mb()
    C.WindowFit.release = release
    mode = "whole input in memory" if a.eager else "streamed from disk"
    print(
        f"capture ({mode}): {len(res.window_starts)} windows, {len(res.timestamps)} output frames, {dt:.0f} s "
        f"({a.iters} + {a.refine_iters} iterations per window, {a.threads} thread)"
    )
    print("resident MB after window k: " + ", ".join(f"{k}: {m:.0f}" for k, m in trace))
    print(
        "| input | reading | input file (MB) | RSS after reading (MB) | peak RSS before capture (MB) | peak RSS after capture (MB) | added by capture (MB) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    print(
        f"| {seq.duration / 60:.3g} min, {a.fps:g} fps, {a.points} pts/frame | {mode} | {path.stat().st_size / 2**20:.0f} | "
        f"{rss_before:.0f} | {before:.0f} | {after:.0f} | {after - before:.0f} |"
    )


if __name__ == "__main__":
    main()

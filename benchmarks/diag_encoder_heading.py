"""How well a heading-reading point-cloud encoder reads the heading of validation windows.

    python benchmarks/diag_encoder_heading.py --data CACHE [--encoder CKPT] [--prior CKPT] [--batches 8]
    python benchmarks/diag_encoder_heading.py --bvh FILE [--starts 4,8,12] [--encoder CKPT] [--prior CKPT]

Windows and clouds as ``primocap train mapping`` draws them for validation (16 per batch);
prints the error of the first reading (the predicted direction) and of the better of the two
front/back readings (the one capture's front/back probe can keep), degrees. With ``--bvh``:
for each 4 s window of the file from ``--starts`` seconds (1000 points, 10 fps, clouds as
capture centres them), the window's true heading (``window_heading``) and the first reading
with four point subsets, degrees.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None)
    ap.add_argument("--bvh", default=None, help="read 4 s windows of this motion file instead")
    ap.add_argument("--starts", default="4,8,12,16,20,24,28,32", help="with --bvh: window starts, seconds")
    ap.add_argument("--encoder", default=None, help="point-cloud encoder (default: the shipped one)")
    ap.add_argument("--prior", default=None, help="its prior (default: the shipped one)")
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.data.prepare import MotionCache
    from primocap.evaluate.models import load_models
    from primocap.geometry.rotations import angle_between
    from primocap.train.data import WindowSampler
    from primocap.train.mapping import TrainMappingConfig, make_batch

    m = load_models(a.prior, a.encoder)
    if a.bvh is not None:
        return windows_of(m, a.bvh, [float(x) for x in a.starts.split(",")])
    if a.data is None:
        raise SystemExit("give --data CACHE or --bvh FILE")
    cfg = TrainMappingConfig(prior=a.prior or "shipped", data=a.data, out="unused")
    body = m.body
    val = WindowSampler(MotionCache.load(a.data), "val", body.modelled_indices, m.norm, mirror=False, seed=cfg.seed + 1)
    first, better = [], []
    with torch.no_grad():
        for i in range(a.batches):
            b, p, mask, _ = make_batch(val, body, body.faces(), m.norm, body.modelled_indices, cfg, 10_000_000 + i)
            h = m.encoder.hypotheses(p, mask, b.t, gen=torch.Generator().manual_seed(0))[0]
            err = torch.rad2deg(angle_between(h, b.heading[:, None]))
            first += err[:, 0].tolist()
            better += err.min(1).values.tolist()
    first, better = np.array(first), np.array(better)
    print(f"{len(first)} windows | first reading: mean {first.mean():.1f}, median {np.median(first):.1f} deg")
    print(
        f"better of the two readings: mean {better.mean():.1f}, median {np.median(better):.1f} deg; "
        f"over 30 deg {100 * (better > 30).mean():.0f} %, over 45 deg {100 * (better > 45).mean():.0f} %"
    )


@torch.no_grad()
def windows_of(m, path: str, starts: list[float]) -> None:
    """Print, per 4 s window of ``path``, its true heading and the encoder's first reading."""
    from primocap.capture.capture import CaptureSettings, WindowFit
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.geometry.rotations import window_heading

    motion = load_motion_any(path, m.body_full)
    print("| window | true heading | first reading, four point subsets | error |")
    print("|---|---:|---|---|")
    for start in starts:
        seq, gt = synthesize(motion, m.body_full, SynthSettings(points=1000, fps=10, start=start, duration=4.0))
        true = float(np.degrees(window_heading(torch.as_tensor(gt["rotations"][:, 0]).float())))
        idx = np.arange(seq.num_frames)
        t0, t1 = float(seq.timestamps[0]), float(seq.timestamps[-1])
        reads = [
            float(
                np.degrees(
                    WindowFit(m.prior, m.encoder, m.body, m.norm, seq, idx, t0, t1, CaptureSettings(seed=k)).starts[0][
                        1
                    ]
                )
            )
            for k in range(4)
        ]
        err = [(r - true + 180) % 360 - 180 for r in reads]
        print(
            f"| from {start:g} s | {true:.0f} | {', '.join(f'{r % 360:.0f}' for r in reads)} | "
            f"{', '.join(f'{e:+.0f}' for e in err)} |",
            flush=True,
        )


if __name__ == "__main__":
    main()

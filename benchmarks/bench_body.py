"""Time the body models: forward and forward+backward for a batch of frames.

Backends: Anny decimated (1,229 vertices), Anny full (13,718), the synthetic tiny body, and an
SMPL-family model when ``PRIMOCAP_SMPL_PATH`` names a model file.

Usage: ``python benchmarks/bench_body.py [--threads 1] [--frames 100] [--repeats 5]
[--device cpu] [--backends anny-decimated anny-full synthetic smpl]``.

Forward runs under ``torch.no_grad``; forward+backward makes the axis-angle rotations, the
shape and the translation leaves, poses the body (rotations through
``roma.rotvec_to_rotmat``) and back-propagates the sum of squared vertex and joint
coordinates. Prints a markdown table of the median over ``--repeats`` runs (after one
warm-up), in milliseconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import roma
import torch

BACKENDS = ("anny-decimated", "anny-full", "synthetic", "smpl")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_ms(fn, repeats: int, device: torch.device) -> float:
    fn()  # warm-up (kernel loading, allocator)
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000.0


def load_backend(name: str):
    from primocap.body.registry import load_body

    if name == "anny-decimated":
        return load_body("anny", resolution="decimated")
    if name == "anny-full":
        return load_body("anny", resolution="full")
    if name == "synthetic":
        return load_body("synthetic")
    if name == "smpl":
        path = os.environ.get("PRIMOCAP_SMPL_PATH")
        if not path:
            return None
        from primocap.body.smpl import SMPLBody

        return SMPLBody.from_file(path)
    raise ValueError(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    ap.add_argument("--frames", type=int, default=100, help="batch size B (frames posed at once)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs; the median is reported")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    B = args.frames

    print(
        f"B={B} frames, float32, device={device}, torch threads={torch.get_num_threads()}, "
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}; "
        f"median of {args.repeats} runs, ms\n"
    )
    print("| body | vertices | joints | forward (ms) | forward+backward (ms) | per frame fwd / fwd+bwd (ms) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in args.backends:
        body = load_backend(name)
        if body is None:
            print(f"| {name} | - | - | skipped (set PRIMOCAP_SMPL_PATH) | - | - |", flush=True)
            continue
        body = body.to(device)
        J, S = body.num_joints, body.shape_dim
        rotvec = (0.3 * torch.randn(B, J, 3, generator=gen)).to(device)
        shape = (0.3 * torch.randn(1, S, generator=gen)).to(device)
        trans = torch.randn(B, 3, generator=gen).to(device)
        R = roma.rotvec_to_rotmat(rotvec)

        def fwd():
            with torch.no_grad():
                return body(shape, R, trans)

        def fwd_bwd():
            rv = rotvec.detach().requires_grad_(True)
            sh = shape.detach().requires_grad_(True)
            tr = trans.detach().requires_grad_(True)
            out = body(sh, roma.rotvec_to_rotmat(rv), tr)
            (out.vertices.square().sum() + out.joints.square().sum()).backward()

        nv = int(fwd().vertices.shape[1])
        t_f = _median_ms(fwd, args.repeats, device)
        t_fb = _median_ms(fwd_bwd, args.repeats, device)
        print(f"| {name} | {nv} | {J} | {t_f:.1f} | {t_fb:.1f} | {t_f / B:.2f} / {t_fb / B:.2f} |", flush=True)


if __name__ == "__main__":
    main()

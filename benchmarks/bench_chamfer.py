"""Time Chamfer distance: kdtree (scipy cKDTree) vs dense (torch.cdist), forward and forward+backward.

Usage: ``python benchmarks/bench_chamfer.py [--threads 1] [--frames 100] [--points 1000]
[--surface 1229 6890 13718] [--repeats 3] [--device cpu] [--dtype float32]``.
Prints a markdown table of the best time over ``--repeats`` runs, in milliseconds.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from primocap.evaluate.metrics import chamfer_distance


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn, repeats: int, device: torch.device) -> float:
    fn()  # warm-up
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best * 1000.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--workers", type=int, default=1, help="cKDTree query workers")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--surface", type=int, nargs="+", default=[1229, 6890, 13718])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--methods", nargs="+", default=["kdtree", "dense"], choices=["kdtree", "dense"])
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    gen = torch.Generator().manual_seed(0)
    T, N = args.frames, args.points

    print(
        f"T={T} frames, N={N} points, {args.dtype}, device={device}, torch threads="
        f"{torch.get_num_threads()}, kdtree workers={args.workers}, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}; best of {args.repeats}, ms\n"
    )
    print("| surface M | method | forward (ms) | forward+backward (ms) | CD (mm) |")
    print("|---:|---|---:|---:|---:|")
    for M in args.surface:
        # body-sized random surface samples; the cloud is a noisy subset of them
        surf = (torch.randn(T, M, 3, generator=gen) * torch.tensor([0.15, 0.1, 0.5])).to(device, dtype)
        pick = torch.randint(0, M, (T, N), generator=gen).to(device)
        noise = (0.01 * torch.randn(T, N, 3, generator=gen)).to(device, dtype)
        pts = torch.gather(surf, 1, pick[..., None].expand(-1, -1, 3)) + noise
        for method in args.methods:

            def fwd():
                with torch.no_grad():
                    return chamfer_distance(pts, surf, method=method, workers=args.workers)

            def fwd_bwd():
                p = pts.detach().requires_grad_(True)
                s = surf.detach().requires_grad_(True)
                chamfer_distance(p, s, method=method, workers=args.workers).backward()

            t_f = _time(fwd, args.repeats, device)
            t_fb = _time(fwd_bwd, args.repeats, device)
            cd = float(fwd()) * 1000.0
            print(f"| {M} | {method} | {t_f:.1f} | {t_fb:.1f} | {cd:.4f} |", flush=True)


if __name__ == "__main__":
    main()

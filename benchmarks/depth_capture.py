"""Depth images captured end to end from the command line: one camera and four cameras.

    python benchmarks/depth_capture.py [--bvh FILE ...] [--cameras 1,4] [--duration 4] [--fps 10] [--out runs/depth]

For each clip (default: the shipped sample) and camera count K, ``primocap synth --depth-cameras K
--floor`` renders depth images of the ground-truth body standing on a floor (16-bit PNG, one
folder per camera with its ``camera.json``), ``primocap capture DIR/depth`` back-projects, merges,
cleans up and captures them, and ``primocap evaluate`` scores the result against the truth.
Prints a markdown table: back-projected points per frame, the share the clean-up dropped, the
capture's Chamfer to its input, Chamfer to the true surface, per-vertex and area-weighted
per-vertex error, height error (mm) and the capture's wall time (start-up included).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bvh", nargs="*", default=None, help="clips (default: the shipped sample)")
    ap.add_argument("--cameras", default="1,4")
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("runs/depth"))
    a = ap.parse_args()
    from _shipped import run_cli as cli

    from primocap.model.shipped import ASSETS

    clips = [Path(p) for p in a.bvh] if a.bvh else [ASSETS / "samples" / "01_03.bvh"]
    print(
        "| clip | cameras | points / frame | dropped (%) | Chamfer to input | Chamfer to truth "
        "| per-vertex | area-weighted | height error | capture s |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for clip in clips:
        for k in map(int, a.cameras.split(",")):
            d = a.out / f"{clip.stem}_{k}cam"
            cli(
                "synth", clip, "--out", d, "--fps", a.fps, "--duration", a.duration,
                "--depth-cameras", k, "--floor", "--force",
            )  # fmt: skip
            res = d.with_suffix(".npz")
            t0 = time.perf_counter()
            out = cli("capture", d / "depth", "--out", res, "--json", "--force").stdout
            wall = time.perf_counter() - t0
            s = json.loads(out.strip().splitlines()[-1])
            ev = json.loads(cli("evaluate", res, "--gt", d / "ground_truth.npz", "--json").stdout)
            n = s["input_points"]
            dropped = 100 * (s["dropped_floor_points"] + s["dropped_far_points"]) / n
            print(
                f"| {clip.stem} | {k} | {n / s['frames_in']:.0f} | {dropped:.0f} | {s['chamfer_mm']:.1f} | {ev['chamfer_mm']:.1f} "
                f"| {ev['vertex_error_mm']:.0f} | {ev['vertex_error_area_mm']:.0f} | {ev['height_error_mm']:.0f} "
                f"| {wall:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()

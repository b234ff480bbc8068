"""Does a capture depend on which way up the input is? The same synthesized cloud (shipped sample
clip, with a floor) captured Z up, Y up (``--up y``) and tilted by 20 degrees (``--up auto``: from
the floor), default settings; prints each capture's Chamfer to its input and the Chamfer between
the captured surfaces (decimated body, mm), back in the Z-up frame.

    python benchmarks/up_axis.py [--points 1000] [--fps 10] [--duration 2] [--out runs/up_axis]
        [--capture-args "--lr-final 0.1"]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--out", type=Path, default=Path("runs/up_axis"))
    ap.add_argument("--capture-args", default="", help="further `primocap capture` options, one string")
    a = ap.parse_args()
    from _shipped import run_cli as cli
    from scipy.spatial import cKDTree

    from primocap.body.anny import AnnyBody
    from primocap.evaluate.evaluate import load_result_motion
    from primocap.geometry.scene import rotation_onto_z
    from primocap.io.pointclouds import read_sequence, write_sequence
    from primocap.model.shipped import ASSETS

    src = a.out / "synth"
    cli(
        "synth",
        ASSETS / "samples" / "01_03.bvh",
        "--out",
        src,
        "--points",
        a.points,
        "--fps",
        a.fps,
        "--duration",
        a.duration,
        "--floor",
        "--force",
    )
    seq = read_sequence(src)
    t = np.radians(20)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    cases = {
        "z up": (np.eye(3), "z"),
        "y up": (rotation_onto_z(np.array([0.0, 1.0, 0.0])).T, "y"),
        "tilted 20 deg": (tilt, "auto"),
    }
    body, verts = AnnyBody("decimated"), {}
    print("| input | --up | Chamfer to input (mm) | surface Chamfer to the Z-up capture (mm) |\n|---|---|---:|---:|")
    for name, (M, up) in cases.items():
        d, out = a.out / name.replace(" ", "_"), a.out / (name.replace(" ", "_") + ".npz")
        write_sequence(
            d, seq.mapped(lambda p, i: (p.astype(np.float64) @ M.T).astype(np.float32)), format="ply", force=True
        )
        summary = json.loads(
            cli("capture", d, "--out", out, "--up", up, "--json", "--force", *a.capture_args.split())
            .stdout.strip()
            .splitlines()[-1]
        )
        m = load_result_motion(out)
        with torch.no_grad():
            v = body(
                torch.as_tensor(m.shape)[None], *[torch.as_tensor(x) for x in (m.rotations, m.trans)]
            ).vertices.numpy()
        verts[name] = v @ M
        cd = [
            0.5 * (cKDTree(y).query(x)[0].mean() + cKDTree(x).query(y)[0].mean())
            for x, y in zip(verts[name], verts["z up"])
        ]
        print(f"| {name} | {up} | {summary['chamfer_mm']:.1f} | {1000 * np.mean(cd):.1f} |", flush=True)


if __name__ == "__main__":
    main()

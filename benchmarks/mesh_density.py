"""Where the body mesh's vertices are: the share of vertices (and of surface area) per body part.

    python benchmarks/mesh_density.py [--resolution full]

Each vertex is assigned to the joint with its largest skinning weight; prints a markdown table
of vertex and area shares for hands (hand, thumb, finger joints), head and neck, and the rest.
This is why primocap reports an area-weighted per-vertex error beside the plain mean.
"""

from __future__ import annotations

import argparse

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", default="full", choices=["full", "decimated"])
    a = ap.parse_args()
    torch.set_num_threads(1)
    from primocap.body.registry import load_body
    from primocap.evaluate.metrics import vertex_areas

    body = load_body("anny", a.resolution)
    idx, w = body.skinning()
    dom = idx[torch.arange(len(idx)), w.argmax(1)]
    with torch.no_grad():
        V = body(torch.zeros(1, body.shape_dim), body.identity_pose(1), torch.zeros(1, 3)).vertices[0]
    area = vertex_areas(V, body.faces())

    def part(name: str) -> str:
        if any(s in name for s in ("Hand", "Thumb", "Finger")):
            return "hands"
        return "head and neck" if ("Head" in name or "Neck" in name) else "rest of the body"

    parts = [part(body.joint_names[int(j)]) for j in dom]
    print(f"Anny {a.resolution}: {len(parts)} vertices")
    print("| part | vertices | surface area |")
    print("|---|---:|---:|")
    for p in ("hands", "head and neck", "rest of the body"):
        sel = torch.tensor([q == p for q in parts])
        print(f"| {p} | {float(sel.float().mean()) * 100:.0f} % | {float(area[sel].sum() / area.sum()) * 100:.0f} % |")


if __name__ == "__main__":
    main()

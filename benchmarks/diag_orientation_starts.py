"""Each front/back start of a capture carried through the whole fit on its own: where a wrong facing
wins the orientation probe, and where the refinement tells the two apart.

    python benchmarks/diag_orientation_starts.py --data CACHE --clip guide_musical [--points 100 --fps 5] [--encoder CKPT --prior CKPT] [--settings JSON] [--default-only] [--subset 1,4]

The clip is a motion of the BENCH set (the CMU clips 01_01 and Boxing_Toes, and the six held-out
motions the README's benchmark command picks; ``--clip``: a substring of its file name), its first
4 s synthesized as ``primocap benchmark`` does. Prints the default capture (the probe's margin and
the final one, each start's facing and score after the probe, and the fitted Chamfers the
confirmation compared), then one capture per starting hypothesis alone (no probe): the fitted Chamfer at
the end of the latent fit, 10, 20 and 40 steps into the refinement and at its end (mm, a mean over
5 steps), and the scores against the ground truth (Chamfer / per-vertex mm, root orientation deg).
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--clip", required=True, help="substring of the motion's file name")
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--fps", type=float, default=5.0)
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--prior", default=None)
    ap.add_argument("--settings", default="{}", help="CaptureSettings overrides, JSON")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--default-only", action="store_true", help="the default capture only, no start alone")
    ap.add_argument("--subset", default=None, help="the default capture from these starts only (indices, 1,4)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.capture import capture as C
    from primocap.cli import _motions
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.benchmark import score
    from primocap.evaluate.models import load_models

    m = load_models(a.prior, a.encoder)
    motions = _motions(
        ["../shared/data/cmu-dev/01_01.bvh", "test", "../shared/data/cmu-dev/Boxing_Toes.bvh"], a.data, m.body_full
    )
    motions = [motions[int(k)] for k in np.linspace(0, len(motions) - 1, 6).round()]  # as --max-motions 6
    picked = [x for x in motions if a.clip in x.source]
    if not picked:
        raise SystemExit(f"no BENCH motion matches {a.clip!r}")
    seq, gt = synthesize(picked[0], m.body_full, SynthSettings(points=a.points, fps=a.fps, duration=4.0, seed=0))
    s = C.CaptureSettings(**json.loads(a.settings))
    probe_margin, only, starts = [], [None if a.subset is None else [int(i) for i in a.subset.split(",")]], []
    real_probe, real_init = C.WindowFit._probe_flips, C.WindowFit.__init__

    def probe(self, *args):
        out = real_probe(self, *args)
        probe_margin.append(self.orientation_margin)
        return out

    def init(self, *args, **kw):
        real_init(self, *args, **kw)
        if not starts:  # every start, as the capture makes them
            starts[:] = [(math.degrees(yaw), flip) for _, yaw, _, flip in self.starts]
        if only[0] is not None:
            self.starts = [self.starts[i] for i in only[0]]

    ranked, confirmed, real_rivals, real_score = [], [], C._rivals, C.WindowFit.fit_score

    def rivals(tried, k, rival_cos):  # the probe's ranking, as the capture sees it
        out = real_rivals(tried, k, rival_cos)
        ranked[:] = [(i, math.degrees(t.facing) % 360, t.score, i == k or i in out) for i, t in enumerate(tried)]
        return out

    def fit_score(self, draws=4):  # the confirmation's comparisons
        v = real_score(self, draws)
        residual = math.degrees(float(self.dpose.detach().norm(dim=-1).pow(2).mean().sqrt()))
        drift = float((self.z.detach() - self.z0).pow(2).mean().sqrt())
        confirmed.append((math.degrees(float(self.yaw.detach()) + self.flip) % 360, v, residual, drift))
        return v

    C.WindowFit._probe_flips, C.WindowFit.__init__, C._rivals, C.WindowFit.fit_score = probe, init, rivals, fit_score
    r = m.capture(seq, s, gt["timestamps"], progress=False)
    C._rivals, C.WindowFit.fit_score = real_rivals, real_score
    sc = score({"rotations": r.rotations, "trans": r.trans, "shape": r.shape}, gt, m.body_full)
    print(f"{picked[0].source} at {a.points} / {a.fps:g}, first window")
    print(
        f"default: probe margin {probe_margin[0]:.3f}, final margin {r.orientation_margin[0]:.3f}; "
        f"{sc['chamfer_mm']:.1f} / {sc['vertex_error_mm']:.0f} mm, {sc['root_deg']:.0f} deg, {r.seconds:.0f} s"
    )
    print(
        "probe (start: facing deg after the heading pick and probe, score mm, * kept or a rival): "
        + ", ".join(f"{i}: {f:.0f}, {sc_:.1f}{'*' if r_ else ''}" for i, f, sc_, r_ in ranked)
    )
    if confirmed:
        print(
            "confirmation (facing deg: fitted Chamfer mm, residual rms deg, latent rms from its start): "
            + ", ".join(f"{f:.0f}: {v:.1f}, {r_:.1f}, {d:.2f}" for f, v, r_, d in confirmed)
        )
    if a.default_only:
        return
    marks = {"latent fit": s.iters, "+10": s.iters + 10, "+20": s.iters + 20, "+40": s.iters + 40, "end": None}
    print("| start (yaw deg, flip) | " + " | ".join(marks) + " | Chamfer / per-vertex (mm), root (deg) |")
    print("|---|" + "---:|" * (len(marks) + 1))
    for k, (yaw, flip) in enumerate(list(starts)):
        only[0] = [k]
        r = m.capture(seq, s, gt["timestamps"], progress=False)
        h = r.history[0]
        at = [float(np.mean(h[max((i or len(h)) - 5, 0) : (i or len(h))])) for i in marks.values()]
        sc = score({"rotations": r.rotations, "trans": r.trans, "shape": r.shape}, gt, m.body_full)
        print(
            f"| {yaw:.0f}, {flip:.2f} | "
            + " | ".join(f"{v:.1f}" for v in at)
            + f" | {sc['chamfer_mm']:.1f} / {sc['vertex_error_mm']:.0f}, {sc['root_deg']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()

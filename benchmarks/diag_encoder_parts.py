"""What the encoder alone gets wrong: its capture scored with parts of the truth put back.

    python benchmarks/diag_encoder_parts.py ../shared/data/cmu-dev/01_01.bvh ../shared/data/cmu-dev/Boxing_Toes.bvh
        [--encoder CKPT --prior CKPT] [--points 1000 --fps 10]

For each motion file, the first 4 s synthesized as BENCH does, captured by the encoder alone
(``iters`` 0, ``refine_iters`` 0), then scored (Chamfer / per-vertex mm against the truth) as it
is and with the true body shape, the true mean root position, the true root trajectory, and the
true root trajectory and orientation put in its place: what remains in the last row is the joint
angles' error.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("motions", nargs="+")
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--prior", default=None)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from primocap.capture.capture import CaptureSettings
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.benchmark import score
    from primocap.evaluate.models import load_models

    models = load_models(a.prior, a.encoder)
    body_full = models.body_full
    rows = ("as captured", "true shape", "true mean root position", "true root trajectory", "true root, all of it")
    print("| motion | " + " | ".join(rows) + " |")
    print("|---|" + "---|" * len(rows))
    for path in a.motions:
        m = load_motion_any(path, body_full)
        seq, gt = synthesize(
            m, body_full, SynthSettings(points=a.points, fps=a.fps, duration=min(4.0, m.duration - 0.05))
        )
        r = models.capture(seq, CaptureSettings(iters=0, refine_iters=0), gt["timestamps"], progress=False)
        got = {"rotations": np.asarray(r.rotations), "trans": np.asarray(r.trans), "shape": r.shape}
        true_trans = np.asarray(gt["trans"])
        root = got["rotations"].copy()
        root[:, 0] = np.asarray(gt["rotations"])[:, 0]
        variants = (
            got,
            dict(got, shape=np.asarray(gt["shape"])),
            dict(got, trans=got["trans"] - got["trans"].mean(0) + true_trans.mean(0)),
            dict(got, trans=true_trans),
            dict(got, trans=true_trans, rotations=root),
        )
        scores = [score(v, gt, body_full) for v in variants]
        name = path.rsplit("/", 1)[-1]
        print(f"| {name} | " + " | ".join(f"{s['chamfer_mm']:.1f} / {s['vertex_error_mm']:.0f}" for s in scores) + " |")


if __name__ == "__main__":
    main()

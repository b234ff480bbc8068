"""How well a heading-reading point-cloud encoder reads the heading of validation windows.

    python benchmarks/diag_encoder_heading.py --data CACHE [--encoder CKPT] [--prior CKPT] [--batches 8]

Windows and clouds as ``primocap train mapping`` draws them for validation (16 per batch);
prints the error of the first reading (the predicted direction) and of the better of the two
front/back readings (the one capture's front/back probe can keep), degrees.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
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


if __name__ == "__main__":
    main()

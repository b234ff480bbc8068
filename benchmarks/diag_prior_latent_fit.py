"""Is a prior's error in its encoder or in its decoder? The amortisation gap, per split.

    python benchmarks/diag_prior_latent_fit.py CHECKPOINT CACHE [--splits train,val,test] [--batch 32]
        [--steps 0,50,200] [--lr 0.03] [--local-weight 1]

Draws ``--batch`` random 3-5 s windows of each split (the training sampler without mirroring or
time scaling, seed 1), starts from the encoder's posterior means and fits the latent codes
alone (Adam, the decoder and shape frozen) to the window's joint positions (the squared error
of every joint on every frame, as the prior's joint loss, plus ``--local-weight`` times the
same with the true root put back, as its local joint loss: without it the codes trade joint
angles for the root's path and the local error grows). Prints global / local MPJPE and the
root height's mean error (mm) at each of ``--steps``, and the decoded root height's swing (its
standard deviation over the window, mm) beside the true one: what the encoder gives (step 0)
against the best the decoder can do from there. A small gap on held-out styles with a large error says the decoder cannot represent
them (capacity, data); a large gap says the encoder maps them badly (amortisation).
"""

from __future__ import annotations

import argparse

import torch

from primocap.body.metrics import posed_joints
from primocap.model.fit import code_fit_loss
from primocap.train.prior import batch_errors


def main():
    from _shipped import prior_diag_arguments, prior_split_windows

    ap = argparse.ArgumentParser()
    prior_diag_arguments(ap, batch=32)
    ap.add_argument("--steps", default="0,50,200")
    ap.add_argument("--lr", type=float, default=0.03)
    ap.add_argument("--local-weight", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    report = sorted({int(x) for x in a.steps.split(",")})
    b, m, norm, windows = prior_split_windows(a)
    for p in m.parameters():
        p.requires_grad_(False)
    s = norm.trans_scale
    print("global / local MPJPE, root height error (mm) after k steps of latent fitting from the encoder's means;")
    print("the decoded root height's swing (standard deviation over the window, mm) at the first and last k\n")
    print("| split | " + " | ".join(f"k = {k}" for k in report) + " | swing, true | swing decoded |")
    print("|---|" + "---:|" * (len(report) + 2))
    for split, bt in windows:
        with torch.no_grad():
            mu, _ = m.encoder(bt.pose6d, bt.trans, bt.t)
            gt = posed_joints(b, bt.pose6d, bt.trans * s, bt.beta)
        z = mu.clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=a.lr)
        cells, swing = [], []
        true_h = bt.trans[..., 2] * s
        for k in range(report[-1] + 1):
            dec = m.decoder(z, bt.beta, bt.t)
            if k in report:
                with torch.no_grad():
                    e = batch_errors(b, dec, bt, norm)
                    h = dec.trans[..., 2] * s
                    herr = float((h - true_h).abs().mean() * 1000)
                    if k in (report[0], report[-1]):
                        swing.append(float(h.std(dim=1).mean() * 1000))
                cells.append(f"{e['mpjpe_mm']:.1f} / {e['local_mm']:.1f} / {herr:.1f}")
            if k == report[-1]:
                break
            loss = code_fit_loss(b, dec, bt.pose6d, bt.trans, bt.beta, s, gt, a.local_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        true_swing = float(true_h.std(dim=1).mean() * 1000)
        decoded = " -> ".join(f"{x:.1f}" for x in swing)
        print(f"| {split} | " + " | ".join(cells) + f" | {true_swing:.1f} | {decoded} |", flush=True)


if __name__ == "__main__":
    main()

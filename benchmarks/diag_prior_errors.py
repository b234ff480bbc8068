"""Where a prior's auto-encoding error comes from, per split and per joint.

    python benchmarks/diag_prior_errors.py CHECKPOINT CACHE [--splits train,val,test] [--batch 64] [--joints]

Decodes ``--batch`` random 3-5 s windows of each split (the training sampler without mirroring
or time scaling, seed 1) from their posterior means and prints global MPJPE, local MPJPE
(ground-truth root put back), root position and root orientation (see
:mod:`primocap.body.metrics`), and the root's vertical swing: the standard deviation of its
height over each window, decoded against true (mm, mean over windows), and its error;
``--joints`` adds each joint's local position error.
"""

from __future__ import annotations

import argparse

import torch

from primocap.body.metrics import posed_joints
from primocap.train.prior import batch_errors


def main():
    from _shipped import prior_diag_arguments, prior_split_windows

    ap = argparse.ArgumentParser()
    prior_diag_arguments(ap, batch=64)
    ap.add_argument("--joints", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    b, m, norm, windows = prior_split_windows(a)
    print(
        "| split | MPJPE (mm) | local (mm) | root position (mm) | root orientation (deg) "
        "| root height swing, decoded / true (mm) | root height error (mm) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    per_joint = {}
    for split, bt in windows:
        with torch.no_grad():
            dec, _, _ = m(bt.pose6d, bt.trans, bt.t, bt.beta, sample=False)
            e = batch_errors(b, dec, bt, norm)
            s = norm.trans_scale
            local6d = torch.cat([bt.pose6d[..., :1, :], dec.pose6d[..., 1:, :]], dim=-2)
            jl = posed_joints(b, local6d, bt.trans * s, bt.beta)
            jg = posed_joints(b, bt.pose6d, bt.trans * s, bt.beta)
            per_joint[split] = (jl - jg).norm(dim=-1).mean((0, 1)) * 1000
            up_dec, up_true = dec.trans[..., 2] * s, bt.trans[..., 2] * s  # (B, n) metres
            swing = (1000 * up_dec.std(1).mean(), 1000 * up_true.std(1).mean())
            up_err = 1000 * (up_dec - up_true).abs().mean()
        print(
            f"| {split} | {e['mpjpe_mm']:.1f} | {e['local_mm']:.1f} | {e['root_mm']:.1f} | {e['root_deg']:.1f} "
            f"| {swing[0]:.1f} / {swing[1]:.1f} | {up_err:.1f} |"
        )
    if a.joints:
        print("\n| joint | " + " | ".join(per_joint) + " |")
        print("|---|" + "---:|" * len(per_joint))
        for j, name in enumerate(b.joint_names):
            print(f"| {name} | " + " | ".join(f"{float(v[j]):.0f}" for v in per_joint.values()) + " |")


if __name__ == "__main__":
    main()

"""Split a prior's auto-encoding error on validation windows into global and local parts.

    python benchmarks/diag_prior_errors.py CHECKPOINT CACHE [--split val]

Prints global MPJPE, root position error, root-relative MPJPE and root orientation error.
"""

import argparse

import roma
import torch

from primocap.body.registry import load_body
from primocap.data.prepare import MotionCache
from primocap.model.checkpoint import load_prior
from primocap.model.config import Normalisation
from primocap.train.data import WindowSampler
from primocap.train.prior import full_rotations


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("cache")
    ap.add_argument("--split", default="val")
    ap.add_argument("--batch", type=int, default=32)
    a = ap.parse_args()
    torch.set_num_threads(1)
    b = load_body("anny")
    c = MotionCache.load(a.cache)
    m, meta = load_prior(a.checkpoint, b)
    norm = Normalisation(**meta["normalisation"])
    bt = WindowSampler(c, a.split, b.modelled_indices, norm, mirror=False, seed=1).batch(10_000_000, a.batch)
    B, n = bt.t.shape
    J = len(b.modelled_indices)
    with torch.no_grad():
        dec, _, _ = m(bt.pose6d, bt.trans, bt.t, bt.beta, sample=False)

        def joints(p6, tr):
            R = full_rotations(p6.reshape(B * n, J, 6), b.modelled_indices, b.num_joints)
            return b(bt.beta.repeat_interleave(n, 0), R, (tr * norm.trans_scale).reshape(B * n, 3)).joints.reshape(B, n, -1, 3)

        jp, jg = joints(dec.pose6d, dec.trans), joints(bt.pose6d, bt.trans)
        rel = (jp - jp[:, :, :1]) - (jg - jg[:, :, :1])
        Rp = full_rotations(dec.pose6d, b.modelled_indices, b.num_joints)[:, :, 0]
        Rg = full_rotations(bt.pose6d, b.modelled_indices, b.num_joints)[:, :, 0]
    print(f"global MPJPE        {float((jp - jg).norm(dim=-1).mean()) * 1000:.1f} mm")
    print(f"root position error {float((jp[:, :, 0] - jg[:, :, 0]).norm(dim=-1).mean()) * 1000:.1f} mm")
    print(f"root-relative MPJPE {float(rel.norm(dim=-1).mean()) * 1000:.1f} mm")
    print(f"root orientation    {float(roma.rotmat_geodesic_distance(Rp, Rg).mean()) * 57.2958:.1f} deg")


if __name__ == "__main__":
    main()

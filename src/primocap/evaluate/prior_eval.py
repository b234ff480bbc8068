"""Evaluate a motion prior by auto-encoding held-out motions (paper Fig. 4).

For each duration, cut non-overlapping windows from every motion, encode all their frames with
the parametric encoder (posterior mean), decode at the same timestamps, and report the mean
per-joint position error (mm) over all body joints (unmodelled joints at rest on both sides).
Windows longer than the training range are "virtually accelerated": time is always normalised
to [0, 1] per window, as in the paper.
"""

from __future__ import annotations

import numpy as np
import torch

from primocap.data.motion import Motion
from primocap.geometry.rotations import rotmat_to_6d
from primocap.model.config import Normalisation
from primocap.train.prior import full_rotations

DEFAULT_DURATIONS = (0.2, 0.5, 1, 2, 3, 4, 5, 6, 8)


def window_batch(motion: Motion, start: float, duration: float, modelled: list[int], norm: Normalisation):
    """One window of a motion as model inputs: pose6d (1,n,J,6), trans (1,n,3), t (1,n), beta (1,S), center (3,)."""
    t = motion.timestamps - motion.timestamps[0]
    idx = np.nonzero((t >= start - 1e-9) & (t <= start + duration + 1e-9))[0]
    R = torch.as_tensor(motion.rotations[idx][:, modelled])
    tr = torch.as_tensor(motion.trans[idx])
    center = torch.cat([tr[:, :2].mean(0), torch.zeros(1)])
    tn = torch.as_tensor(((t[idx] - t[idx[0]]) / duration).astype(np.float32))
    beta = torch.as_tensor(motion.shape)
    return rotmat_to_6d(R)[None], ((tr - center) / norm.trans_scale)[None], tn[None], beta[None], center, idx


@torch.no_grad()
def evaluate_prior(model, meta: dict, motions: list[Motion], body, durations=DEFAULT_DURATIONS, max_windows: int = 8) -> dict:
    """-> {"durations": [...], "mpjpe_mm": [...], "windows": [...]} (NaN where no motion is long enough)."""
    norm = Normalisation(**{k: v for k, v in meta["normalisation"].items()})
    modelled = body.modelled_indices
    res = {"durations": [], "mpjpe_mm": [], "windows": []}
    for d in durations:
        errs = []
        for m in motions:
            if m.duration + 1e-6 < d:
                continue
            starts = np.arange(0, m.duration - d + 1e-6, d)[:max_windows]
            for s in starts:
                p6, tr, t, beta, center, idx = window_batch(m, float(s), float(d), modelled, norm)
                if p6.shape[1] < 2:
                    continue
                dec, _, _ = model(p6, tr, t, beta, sample=False)
                Rp = full_rotations(dec.pose6d[0], modelled, body.num_joints)
                Tp = dec.trans[0] * norm.trans_scale + center
                Rg = full_rotations(p6[0], modelled, body.num_joints)
                Tg = tr[0] * norm.trans_scale + center
                jp = body(beta, Rp, Tp).joints
                jg = body(beta, Rg, Tg).joints
                errs.append(float((jp - jg).norm(dim=-1).mean() * 1000))
        res["durations"].append(float(d))
        res["mpjpe_mm"].append(float(np.mean(errs)) if errs else float("nan"))
        res["windows"].append(len(errs))
    return res


def plot_curve(res: dict, png, title: str = "prior auto-encoding error") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from primocap.io.atomic import atomic_path

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(res["durations"], res["mpjpe_mm"], "o-")
    ax.axvspan(3, 5, color="0.9", label="training durations")
    ax.set_xlabel("sequence duration (s)")
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)

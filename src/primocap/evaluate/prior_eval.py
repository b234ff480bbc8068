"""Evaluate a motion prior by auto-encoding held-out motions (paper Fig. 4).

For each duration, cut non-overlapping windows from every motion, encode all their frames with
the parametric encoder (posterior mean; with ``fit_steps``, those codes then fitted to the
window's joints: :func:`primocap.model.fit.fit_codes`), decode at the same timestamps, and report the mean
per-joint position error (mm) over all body joints (unmodelled joints at rest on both sides).
Windows longer than the training range are "virtually accelerated": time is always normalised
to [0, 1] per window, as in the paper.
"""

from __future__ import annotations

import numpy as np
import torch

from primocap.body.metrics import motion_errors
from primocap.data.motion import Motion
from primocap.geometry.rotations import rotmat_to_6d
from primocap.model.config import Normalisation
from primocap.model.fit import fit_codes

DEFAULT_DURATIONS = (0.2, 0.5, 1, 2, 3, 4, 5, 6, 8)


def window_batch(motion: Motion, start: float, duration: float, modelled: list[int], norm: Normalisation):
    """One window of a motion as model inputs: pose6d (1,n,J,6), trans (1,n,3), t (1,n), beta (1,S),
    normalised by ``norm`` (:meth:`Normalisation.window`), and the frame indices."""
    t = motion.timestamps - motion.timestamps[0]
    idx = np.nonzero((t >= start - 1e-9) & (t <= start + duration + 1e-9))[0]
    R = torch.as_tensor(motion.rotations[idx][:, modelled])
    root, trn, _, _ = norm.window(R[:, 0], torch.as_tensor(motion.trans[idx]))
    R = torch.cat([root[:, None], R[:, 1:]], dim=1)
    tn = torch.as_tensor(((t[idx] - t[idx[0]]) / duration).astype(np.float32))
    beta = torch.as_tensor(motion.shape)
    return rotmat_to_6d(R)[None], trn[None], tn[None], beta[None], idx


def window_starts(motion: Motion, duration: float, max_windows: int) -> tuple[np.ndarray, float]:
    """Starts of the non-overlapping windows of ``duration`` s, and the duration to use: a clip
    at most one frame interval shorter than ``duration`` gives one window, the whole clip."""
    d = duration
    if motion.duration + 1e-6 < d:
        dt = float(np.median(np.diff(motion.timestamps))) if motion.num_frames > 1 else 0.0
        if motion.duration + dt + 1e-6 < d:
            return np.zeros(0), d
        d = motion.duration
    return np.arange(0, motion.duration - d + 1e-6, d)[:max_windows], d


@torch.no_grad()
def evaluate_prior(
    model,
    meta: dict,
    motions: list[Motion],
    body,
    durations=DEFAULT_DURATIONS,
    max_windows: int = 8,
    fit_steps: int = 0,
) -> dict:
    """-> {"durations", "mpjpe_mm", "local_mm", "root_mm", "root_deg", "windows"}: one entry per
    duration, each error the mean over windows (NaN where no motion is long enough); see
    :func:`primocap.body.metrics.motion_errors`. ``fit_steps``: steps of fitting each window's
    codes to its joints before decoding (0: the encoder's codes, the auto-encoding error)."""
    norm = Normalisation(**{k: v for k, v in meta["normalisation"].items()})
    modelled = body.modelled_indices
    keys = ("mpjpe_mm", "local_mm", "root_mm", "root_deg")
    res = {"durations": [], **{k: [] for k in keys}, "windows": []}
    for d in durations:
        rows = []
        for m in motions:
            starts, dm = window_starts(m, float(d), max_windows)
            for s in starts:
                p6, tr, t, beta, idx = window_batch(m, float(s), dm, modelled, norm)
                if p6.shape[1] < 2:
                    continue
                sc = norm.trans_scale
                dec = model.decoder(fit_codes(model, body, p6, tr, t, beta, sc, fit_steps), beta, t)
                rows.append(motion_errors(body, dec.pose6d, dec.trans * sc, p6, tr * sc, beta))
        res["durations"].append(float(d))
        for k in keys:
            res[k].append(float(np.mean([r[k] for r in rows])) if rows else float("nan"))
        res["windows"].append(len(rows))
    return res


def plot_curve(res: dict, png, title: str = "prior auto-encoding error", force: bool = True) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from primocap.io.atomic import atomic_path

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(res["durations"], res["mpjpe_mm"], "o-", label="global MPJPE")
    if "local_mm" in res:
        ax.plot(res["durations"], res["local_mm"], "s--", label="local (ground-truth root)")
    ax.axvspan(3, 5, color="0.9", label="training durations")
    ax.set_xlabel("sequence duration (s)")
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    with atomic_path(png, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)

"""Set-up shared by the benchmark scripts: the shipped models, a long sample motion, and the
prior diagnostics' arguments and windows."""

from __future__ import annotations

from dataclasses import replace

import numpy as np


def shipped_models(encoder=None, prior=None):
    """-> (decimated body, full body, prior, point-cloud encoder, normalisation), as shipped
    (``encoder``, ``prior``: other checkpoints, the encoder trained into that prior)."""
    from primocap.evaluate.models import load_models

    m = load_models(prior, encoder)
    return m.body, m.body_full, m.prior, m.encoder, m.norm


def run_cli(*args):
    """Run ``primocap ARGS`` in a child process (as a user would); -> the completed process. Exits
    with the command's stderr when it fails."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "primocap.cli", *map(str, args)], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr)
    return r


def clips_named(cache, split: str, names: str) -> list[int]:
    """Clip indices of ``split`` whose file name contains one of the comma-separated ``names``."""
    wanted = names.split(",")
    picked = [c for c in cache.clip_indices(split) if any(k in cache.clips[c]["name"] for k in wanted)]
    if not picked:
        raise SystemExit(f"no {split} clip matches {names!r}")
    return picked


def nearest_frames(t_out, t_in):
    """Index, for each time of ``t_in`` (seconds), of the nearest time of ``t_out``."""
    return np.abs(np.asarray(t_out)[None] - np.asarray(t_in)[:, None]).argmin(1)


def looped_sample(body, seconds: float):
    """The shipped sample clip on ``body``, played back and forth (ping-pong) to last ``seconds``."""
    from primocap.data.load import load_motion_any
    from primocap.model.shipped import ASSETS

    motion = load_motion_any(ASSETS / "samples" / "01_03.bvh", body)
    reps = int(np.ceil(seconds / motion.duration)) + 1
    t = np.concatenate(
        [motion.timestamps - motion.timestamps[0] + k * (motion.duration + 1 / 120) for k in range(reps)]
    )
    idx = np.concatenate(
        [np.arange(motion.num_frames) if k % 2 == 0 else np.arange(motion.num_frames)[::-1] for k in range(reps)]
    )
    return replace(motion, timestamps=t, rotations=motion.rotations[idx], trans=motion.trans[idx])


def prior_diag_arguments(ap, batch: int) -> None:
    """The prior diagnostics' arguments: CHECKPOINT CACHE [--splits train,val,test] [--batch N]."""
    ap.add_argument("checkpoint")
    ap.add_argument("cache")
    ap.add_argument("--splits", default="train,val,test")
    ap.add_argument("--batch", type=int, default=batch)


def prior_split_windows(a):
    """-> (decimated Anny body, prior, normalisation, iterator of (split, batch)): the prior of
    ``a.checkpoint`` and, for each of ``a.splits``, ``a.batch`` random 3-5 s windows of
    ``a.cache`` (the training sampler without mirroring or time scaling, seed 1)."""
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.model.checkpoint import load_prior
    from primocap.model.config import Normalisation
    from primocap.train.data import WindowSampler

    body = load_body("anny")
    cache = MotionCache.load(a.cache)
    model, meta = load_prior(a.checkpoint, body)
    norm = Normalisation(**meta["normalisation"])
    windows = (
        (
            split,
            WindowSampler(cache, split, body.modelled_indices, norm, mirror=False, seed=1).batch(10_000_000, a.batch),
        )
        for split in a.splits.split(",")
    )
    return body, model, norm, windows

"""How far are the held-out styles' poses from every pose the prior was trained on?

    python benchmarks/diag_pose_coverage.py CACHE [--splits val,test,train] [--query-stride 5]
        [--train-stride 2] [--no-mirror] [--mix whole,upper,limbs] [--threads 1]

For each query frame of a split (every ``--query-stride``-th frame), the nearest training frame
(every ``--train-stride``-th, and its left/right mirror image unless ``--no-mirror``, as the
prior is trained) by local MPJPE: the joints of Anny's mean body posed with the root's
rotation and translation removed, so the distance is the "local" MPJPE of
:func:`primocap.body.metrics.motion_errors` between the two poses. It is what a model that could
only reproduce training poses, frame by frame and perfectly, would score: a floor for pure
memorisation, to set beside the prior's local error. Training frames are compared with the
other training clips only (leave one clip out). The 16 nearest by squared distance are
re-ranked by the exact MPJPE.

``--mix`` also scores poses composed of parts of training frames, as the mixing augmentations of
:class:`primocap.train.data.WindowSampler` make them: ``upper`` takes the upper body
(:func:`~primocap.train.data.upper_body_joints`) and the rest from two frames, ``limbs`` the trunk
and each limb (:func:`~primocap.train.data.limb_parts`) from its own frame. Each part's frame is
the nearest by the joints it moves (the other parts' rotations left at identity), so the
composed pose's error is an upper bound on the best such composition.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def root_frame_poses(body, cache, clips: list[int], stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(F, J, 6) modelled rotations with the root's set to identity; (F,) clip index."""
    from primocap.geometry.rotations import rotmat_to_6d

    mod = body.modelled_indices
    out, ids = [], []
    for c in clips:
        a, b = int(cache.offsets[c]), int(cache.offsets[c + 1])
        r6 = torch.from_numpy(np.asarray(cache.rot6d[a:b:stride], dtype=np.float32))[:, mod]
        r6[:, 0] = rotmat_to_6d(torch.eye(3))
        out.append(r6)
        ids.append(torch.full((len(r6),), c))
    return torch.cat(out), torch.cat(ids)


def joints(body, r6: torch.Tensor) -> torch.Tensor:
    """(F, J, 6) -> (F, Ja, 3) joints of the mean body, root at the origin."""
    from primocap.body.metrics import posed_joints

    beta = torch.zeros(1, body.shape_dim)
    return torch.cat([posed_joints(body, r[None], torch.zeros(1, len(r), 3), beta)[0] for r in r6.split(8192)])


def mirrored(body, r6: torch.Tensor) -> torch.Tensor:
    """The left/right mirror images of root-frame poses (F, J, 6), as the training windows'."""
    from primocap.geometry.rotations import rotmat_to_6d, sixd_to_rotmat
    from primocap.train.data import mirror_permutation

    mod = list(body.modelled_indices)
    perm = mirror_permutation(body.joint_names)
    twin = [mod.index(perm[j]) if perm[j] in mod else i for i, j in enumerate(mod)]
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    return rotmat_to_6d((M @ sixd_to_rotmat(r6) @ M)[:, twin])


def nearest(
    q: torch.Tensor, qid: torch.Tensor, ref: torch.Tensor, rid: torch.Tensor, k: int = 16
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q,) local MPJPE (m) from each query pose (Q, P, 3) to its nearest reference pose (R, P, 3)
    of another clip, and (Q,) the reference's index."""
    R = ref.reshape(len(ref), -1)
    rn = R.pow(2).sum(-1)
    dist, index = [], []
    for qs, ids in zip(q.split(256), qid.split(256)):
        Q = qs.reshape(len(qs), -1)
        d2 = torch.addmm(rn, Q, R.T, beta=1.0, alpha=-2.0) + Q.pow(2).sum(-1, keepdim=True)
        d2.masked_fill_(ids[:, None] == rid[None], float("inf"))
        d2k, cand = d2.topk(k, largest=False)  # (b, k)
        e = (qs[:, None] - ref[cand]).norm(dim=-1).mean(-1)  # (b, k)
        e[d2k.isinf()] = float("inf")
        best = e.min(-1)
        dist.append(best.values)
        index.append(cand.gather(1, best.indices[:, None])[:, 0])
    return torch.cat(dist), torch.cat(index)


def composed(body, parts: list[list[int]], q6, qid, ref6, rid) -> torch.Tensor:
    """(Q,) local MPJPE (m) of each query pose against a pose composed part by part of reference
    frames (``parts``: lists of modelled-joint indices covering them all, the first with the root),
    each part's frame the nearest by the joints it moves, the other parts at identity."""
    from primocap.geometry.rotations import rotmat_to_6d
    from primocap.train.data import descendants

    mod = body.modelled_indices
    eye = rotmat_to_6d(torch.eye(3))
    out = torch.empty_like(q6)
    for part in parts:
        moved = descendants(body.parents, [mod[j] for j in part])
        others = [j for j in range(len(mod)) if j not in part]
        qp, rp = q6.clone(), ref6.clone()
        qp[:, others], rp[:, others] = eye, eye
        _, idx = nearest(joints(body, qp)[:, moved], qid, joints(body, rp)[:, moved], rid)
        out[:, part] = ref6[idx][:, part]
    return (joints(body, out) - joints(body, q6)).norm(dim=-1).mean(-1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--splits", default="val,test,train")
    ap.add_argument("--query-stride", type=int, default=5)
    ap.add_argument("--train-stride", type=int, default=2)
    ap.add_argument("--no-mirror", action="store_true")
    ap.add_argument("--mix", default="whole", help="comma list of whole, upper, limbs (module docstring)")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    from primocap.runtime import configure_cpu

    configure_cpu(a.threads)
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.train.data import limb_parts, upper_body_joints

    body = load_body("anny", resolution="decimated")
    cache = MotionCache.load(a.cache)
    mod = list(body.modelled_indices)
    upper = [mod.index(j) for j in upper_body_joints(body.joint_names, body.parents) if j in mod]
    parts = {
        "whole": [list(range(len(mod)))],
        "upper": [[j for j in range(len(mod)) if j not in upper], upper],
        "limbs": [[mod.index(j) for j in p if j in mod] for p in limb_parts(body.parents)],
    }
    mixes = a.mix.split(",")
    if unknown := set(mixes) - set(parts):
        ap.error(f"--mix: unknown {sorted(unknown)}; choose among {sorted(parts)}")
    with torch.no_grad():
        ref6, rid = root_frame_poses(body, cache, cache.clip_indices("train"), a.train_stride)
        if not a.no_mirror:
            ref6, rid = torch.cat([ref6, mirrored(body, ref6)]), torch.cat([rid, rid])
        print(f"{len(ref6)} reference poses (training split{'' if a.no_mirror else ' and its mirror images'})\n")
        print(
            "| split | composed of | query frames | nearest training pose, local MPJPE mean (mm) | median | 90th percentile |"
        )
        print("|---|---|---:|---:|---:|---:|")
        for split in a.splits.split(","):
            q6, qid = root_frame_poses(body, cache, cache.clip_indices(split), a.query_stride)
            for mix in mixes:
                e = composed(body, [p for p in parts[mix] if p], q6, qid, ref6, rid).numpy() * 1000
                print(
                    f"| {split} | {mix} | {len(q6)} | {e.mean():.1f} | {np.median(e):.1f} | {np.percentile(e, 90):.1f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()

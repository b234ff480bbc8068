"""How far are the held-out styles' poses from every pose the prior was trained on?

    python benchmarks/diag_pose_coverage.py CACHE [--splits val,test,train] [--query-stride 5]
        [--train-stride 2] [--no-mirror] [--threads 1]

For each query frame of a split (every ``--query-stride``-th frame), the nearest training frame
(every ``--train-stride``-th, and its left/right mirror image unless ``--no-mirror``, as the
prior is trained) by local MPJPE: the joints of Anny's mean body posed with the root's
rotation and translation removed, so the distance is the "local" MPJPE of
:func:`primocap.body.metrics.motion_errors` between the two poses. It is what a model that could
only reproduce training poses, frame by frame and perfectly, would score: a floor for pure
memorisation, to set beside the prior's local error. Training frames are compared with the
other training clips only (leave one clip out). The 16 nearest by squared distance are
re-ranked by the exact MPJPE.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def root_frame_joints(body, cache, clips: list[int], stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(F, J, 3) joints of the mean body with the root at the origin, unrotated; (F,) clip index."""
    from primocap.body.metrics import posed_joints
    from primocap.geometry.rotations import rotmat_to_6d

    mod = body.modelled_indices
    out, ids = [], []
    for c in clips:
        a, b = int(cache.offsets[c]), int(cache.offsets[c + 1])
        r6 = torch.from_numpy(np.asarray(cache.rot6d[a:b:stride], dtype=np.float32))[:, mod]
        r6[:, 0] = rotmat_to_6d(torch.eye(3))
        beta = torch.zeros(1, body.shape_dim)
        out.append(posed_joints(body, r6[None], torch.zeros(1, len(r6), 3), beta)[0])
        ids.append(torch.full((len(r6),), c))
    return torch.cat(out), torch.cat(ids)


def nearest(q: torch.Tensor, qid: torch.Tensor, ref: torch.Tensor, rid: torch.Tensor, k: int = 16) -> torch.Tensor:
    """(Q,) local MPJPE (m) from each query pose to its nearest reference pose of another clip."""
    R = ref.reshape(len(ref), -1)
    rn = R.pow(2).sum(-1)
    out = []
    for qs, ids in zip(q.split(256), qid.split(256)):
        Q = qs.reshape(len(qs), -1)
        d2 = torch.addmm(rn, Q, R.T, beta=1.0, alpha=-2.0) + Q.pow(2).sum(-1, keepdim=True)
        d2.masked_fill_(ids[:, None] == rid[None], float("inf"))
        d2k, cand = d2.topk(k, largest=False)  # (b, k)
        e = (qs[:, None] - ref[cand]).norm(dim=-1).mean(-1)  # (b, k)
        e[d2k.isinf()] = float("inf")
        out.append(e.min(-1).values)
    return torch.cat(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--splits", default="val,test,train")
    ap.add_argument("--query-stride", type=int, default=5)
    ap.add_argument("--train-stride", type=int, default=2)
    ap.add_argument("--no-mirror", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    from primocap.runtime import configure_cpu

    configure_cpu(a.threads)
    from primocap.body.registry import load_body
    from primocap.data.prepare import MotionCache
    from primocap.train.data import mirror_permutation

    body = load_body("anny", resolution="decimated")
    cache = MotionCache.load(a.cache)
    with torch.no_grad():
        ref, rid = root_frame_joints(body, cache, cache.clip_indices("train"), a.train_stride)
        if not a.no_mirror:
            perm = mirror_permutation(body.joint_names)
            ref = torch.cat([ref, ref[:, perm] * torch.tensor([-1.0, 1.0, 1.0])])
            rid = torch.cat([rid, rid])
        print(f"{len(ref)} reference poses (training split{'' if a.no_mirror else ' and its mirror images'})\n")
        print("| split | query frames | nearest training pose, local MPJPE mean (mm) | median | 90th percentile |")
        print("|---|---:|---:|---:|---:|")
        for split in a.splits.split(","):
            q, qid = root_frame_joints(body, cache, cache.clip_indices(split), a.query_stride)
            e = nearest(q, qid, ref, rid).numpy() * 1000
            print(
                f"| {split} | {len(q)} | {e.mean():.1f} | {np.median(e):.1f} | {np.percentile(e, 90):.1f} |", flush=True
            )


if __name__ == "__main__":
    main()

"""The `perframe-slerp` baseline (paper's VPoser+SLERP), rebuilt on our body.

Each input frame gets its own pose latent (the per-frame pose VAE of
:mod:`primocap.model.pose_vae`), global orientation (6D) and translation; the body shape is
shared. All are fitted by Chamfer to that frame's cloud with Adam (frames batched, independent).
The orientation starts from the best of four yaw hypotheses for the whole sequence, each
fitted for ``pick_iters`` steps first (a mean-pose Chamfer cannot tell front from back), and the
translation from the cloud centroid. Output frames are interpolated between fitted input frames: SLERP for
rotations, linear for translations.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from primocap.data.motion import interpolate_pose
from primocap.geometry.chamfer import chamfer_distance
from primocap.geometry.rotations import rotmat_to_6d, sixd_to_rotmat
from primocap.geometry.sampling import sample_surface_padded
from primocap.io.pointclouds import PointCloudSequence


def _yaw(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def fit_perframe(
    seq: PointCloudSequence,
    pose_vae,
    body,
    body_full,
    out_timestamps,
    iters: int = 150,
    lr: float = 0.03,
    fit_points: int = 1000,
    surface_samples: int = 2000,
    seed: int = 0,
    headings: int = 4,
    pick_iters: int = 15,
) -> dict:
    t0 = time.time()
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    pts = [
        torch.as_tensor(p if len(p) <= fit_points else p[rng.choice(len(p), fit_points, replace=False)])
        for p in seq.points
    ]
    n = len(pts)
    joints = body.modelled_indices
    L = pose_vae.cfg.latent_dim
    for p in pose_vae.parameters():
        p.requires_grad_(False)
    beta = torch.zeros(body.shape_dim)
    rest_root = body.rest_joints(beta[None])[0, 0].detach()
    cent = torch.stack([p.mean(0) for p in pts])
    z = torch.zeros(n, L)

    def rotations(z, root6):
        R = torch.eye(3).expand(n, body.num_joints, 3, 3).clone()
        R[:, joints[1:]] = pose_vae.decode(z)
        R[:, 0] = sixd_to_rotmat(root6)
        return R

    def surface(b, R, T, beta, k):
        V = b(beta[None], R, T).vertices
        return sample_surface_padded(V, b.faces(), k, gen)

    def fit(z, root6, trans, beta, steps):
        z, root6, trans, beta = (x.detach().clone().requires_grad_(True) for x in (z, root6, trans, beta))
        opt = torch.optim.Adam(
            [{"params": [z, root6], "lr": lr}, {"params": [trans], "lr": lr * 0.2}, {"params": [beta], "lr": lr * 0.5}]
        )
        for _ in range(steps):
            S = surface(body, rotations(z, root6), trans, beta, surface_samples)
            loss = chamfer_distance(pts, S) + 1e-3 * z.pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            cd = chamfer_distance(
                pts, surface(body, rotations(z, root6), trans, beta, surface_samples), reduction="none"
            )
        return cd, z.detach(), root6.detach(), trans.detach(), beta.detach()

    # one heading for the sequence: the best of `headings` yaw hypotheses by total Chamfer after
    # a short fit (a mean-pose Chamfer cannot tell front from back; per-frame picks flip frames)
    best = None
    for k in range(headings):
        root6 = rotmat_to_6d(_yaw(2 * math.pi * k / headings)).expand(n, 6).clone()
        cd, zk, rk, tk, bk = fit(z, root6, cent - rest_root, beta, pick_iters if headings > 1 else 0)
        if best is None or float(cd.mean()) < float(best[0].mean()):
            best = [cd, zk, rk, tk, bk]
    _, z, root6, trans, beta = fit(*best[1:], iters)  # from the heading fit, its shape included
    with torch.no_grad():
        R = rotations(z, root6)
        allp = [torch.as_tensor(p) for p in seq.points]
        cd_in = float(chamfer_distance(allp, surface(body_full, R, trans, beta, 10000))) * 1000
        Ro, To = interpolate_pose(seq.timestamps, R.numpy(), trans.numpy(), out_timestamps)
    return {
        "timestamps": np.asarray(out_timestamps),
        "rotations": Ro,
        "trans": To,
        "shape": beta.detach().numpy(),
        "chamfer_mm": cd_in,
        "seconds": time.time() - t0,
    }

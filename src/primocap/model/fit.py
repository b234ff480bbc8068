"""Semi-amortised encoding: the prior's codes fitted to the motion they encode.

The motion encoder maps a motion to its latent primitives in one pass (amortised inference). On
styles it was not trained on, the codes it gives decode further from the motion than codes the
decoder can hold (the amortisation gap, ``benchmarks/diag_prior_latent_fit.py``). A few
gradient steps on the codes alone, from the encoder's posterior means, close most of it, as
capture's latent fit (eq. 6) does against point clouds.

Shapes: B windows, n frames, J modelled joints, m primitives of D, S shape dims; translations
normalised (divided by ``trans_scale`` metres), as the prior reads them.
"""

from __future__ import annotations

import torch

from primocap.body.metrics import posed_joints
from primocap.errors import PrimocapError


def code_fit_loss(body, dec, pose6d, trans, beta, trans_scale: float, target, local_weight: float = 1.0):
    """The codes' fitting loss: mean squared joint-position error (m^2) of the decoded motion
    ``dec`` against ``target`` (B, n, Ja, 3) metres (the true motion's joints), plus
    ``local_weight`` times the same with the true root (``pose6d``, ``trans``) put back, so that
    the codes do not trade joint angles for the root's path."""
    loss = (posed_joints(body, dec.pose6d, dec.trans * trans_scale, beta) - target).pow(2).sum(-1).mean()
    if local_weight:
        local6d = torch.cat([pose6d[..., :1, :], dec.pose6d[..., 1:, :]], dim=-2)
        local = (posed_joints(body, local6d, trans * trans_scale, beta) - target).pow(2).sum(-1).mean()
        loss = loss + local_weight * local
    return loss


def fit_codes(
    model,
    body,
    pose6d: torch.Tensor,
    trans: torch.Tensor,
    t: torch.Tensor,
    beta: torch.Tensor,
    trans_scale: float,
    steps: int,
    lr: float = 0.03,
    local_weight: float = 1.0,
) -> torch.Tensor:
    """Latent primitives (B, m, D) of a motion: the encoder's posterior means, then ``steps`` Adam
    steps (rate ``lr``) on the codes alone (the decoder and the shape fixed) against
    :func:`code_fit_loss` on every frame.

    Args:
        model: a :class:`primocap.model.prior.MotionPrior`; its parameters get no gradients.
        pose6d: (B, n, J, 6); trans: (B, n, 3) normalised; t: (B, n) normalised times;
            beta: (B, S).
        steps: 0 gives the encoder's means.
    """
    if steps < 0:
        raise PrimocapError(f"fit steps must be >= 0, got {steps}")
    with torch.no_grad():
        z = model.encoder(pose6d, trans, t)[0].clone()
        if steps == 0:
            return z
        target = posed_joints(body, pose6d, trans * trans_scale, beta)
    z.requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            dec = model.decoder(z, beta, t)
            loss = code_fit_loss(body, dec, pose6d, trans, beta, trans_scale, target, local_weight)
            (grad,) = torch.autograd.grad(loss, [z])
            z.grad = grad
            opt.step()
    return z.detach()

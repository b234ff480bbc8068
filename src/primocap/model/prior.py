"""The motion prior: parametric encoder + implicit-in-time decoder of latent primitives.

Shapes: B sequences, n frames, m primitives, D latent dims, J modelled joints, S shape dims.
Time is normalised to [0, 1] per window; translations are normalised (see
:class:`primocap.model.config.Normalisation`). Rotations are 6D (first two columns, see
:mod:`primocap.geometry.rotations`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from primocap.geometry.rotations import sixd_to_rotmat
from primocap.model.config import PriorConfig
from primocap.model.layers import SequenceToPrimitives, mlp, time_encoding

IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


@dataclass
class Decoded:
    """Decoder output.

    Attributes:
        pose6d: (B, n, J, 6) blended local rotations (6D, not yet orthonormalised).
        rotations: (B, n, J, 3, 3) orthonormalised rotations.
        trans: (B, n, 3) normalised root translation.
        seg_pose6d: (B, k, n, J, 6) per-segment poses after R_i of the k primitives decoded at
            each frame (k = m, or ``PriorConfig.blend_top_k``: those of largest mask at that frame).
        seg_trans: (B, k, n, 3) their translations after R_i.
        masks: (B, k, n) their Gaussian temporal masks G_i(t).
        durations: (B, m) d_i; starts: (B, m) tau_i (normalised time).
    """

    pose6d: torch.Tensor
    rotations: torch.Tensor
    trans: torch.Tensor
    seg_pose6d: torch.Tensor
    seg_trans: torch.Tensor
    masks: torch.Tensor
    durations: torch.Tensor
    starts: torch.Tensor


class ParametricEncoder(nn.Module):
    """Per-frame (6D rotations of the modelled joints, normalised translation) through one shared
    perceptron, then the transformer to m Gaussians."""

    def __init__(self, cfg: PriorConfig):
        super().__init__()
        self.frame = nn.Sequential(nn.Linear(cfg.frame_dim, cfg.d_model), nn.GELU())
        self.seq = SequenceToPrimitives(cfg.d_model, cfg, layers=cfg.motion_layers)
        self.height_gain = cfg.height_gain

    def forward(self, pose6d: torch.Tensor, trans: torch.Tensor, t: torch.Tensor, mask: torch.Tensor | None = None):
        """pose6d (B, n, J, 6), trans (B, n, 3) normalised, t (B, n) in [0, 1] -> mu, logvar (B, m, D)."""
        B, n = pose6d.shape[:2]
        if self.height_gain != 1.0:
            trans = torch.cat([trans[..., :2], trans[..., 2:] * self.height_gain], dim=-1)
        x = torch.cat([pose6d.reshape(B, n, -1), trans], dim=-1)
        return self.seq(self.frame(x), t, mask)


class ImplicitDecoder(nn.Module):
    """(z_1..z_m, beta, t) -> pose and translation at any normalised times t (paper eq. 1)."""

    def __init__(self, cfg: PriorConfig):
        super().__init__()
        self.cfg = cfg
        tdim = 1 + 2 * cfg.time_frequencies
        out = cfg.num_joints * 6 + 3
        self.primitive = mlp(
            [cfg.latent_dim + cfg.shape_dim + tdim] + [cfg.primitive_hidden] * (cfg.primitive_layers - 1) + [out], 0.1
        )
        # segment MLP -> duration (1), yaw (cos, sin) (2), translation (3)
        self.segment = mlp([cfg.latent_dim + cfg.shape_dim, cfg.segment_hidden, cfg.segment_hidden, 6], 0.1)
        m = cfg.num_primitives
        with torch.no_grad():  # start at d_i = 1/m, R_i = identity
            self.segment[-1].bias.copy_(torch.tensor([math.log(math.expm1(1.0 / m)), 1.0, 0.0, 0.0, 0.0, 0.0]))
        self.register_buffer("identity6d", torch.tensor(IDENTITY_6D), persistent=False)
        self.register_buffer("fixed_shape", None, persistent=False)
        """(S,): the one body shape of a prior's training motions, which it then decodes every
        motion with, whatever ``beta`` is given (the decoder never saw another: fed one, it
        decodes another motion; the body model still takes the real shape). None: ``beta``."""

    def segments(self, z: torch.Tensor, beta: torch.Tensor):
        """-> durations (B, m), starts (B, m), yaw rotations (B, m, 3, 3), translations (B, m, 3)."""
        B, m, _ = z.shape
        beta = self.shape_input(beta)
        s = self.segment(torch.cat([z, beta[:, None].expand(-1, m, -1)], dim=-1))
        if self.cfg.fixed_segments:
            d = torch.full((B, m), 1.0 / m, dtype=z.dtype, device=z.device)
        else:
            d = F.softplus(s[..., 0]) + 1e-3
        tau = torch.cumsum(d, dim=-1) - d
        cs = F.normalize(s[..., 1:3], dim=-1, eps=1e-6)
        c, si = cs[..., 0], cs[..., 1]
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        R = torch.stack([c, -si, zero, si, c, zero, zero, zero, one], -1).reshape(B, m, 3, 3)
        return d, tau, R, s[..., 3:6]

    def shape_input(self, beta: torch.Tensor) -> torch.Tensor:
        """The shape the decoder takes for ``beta`` (B, S): ``fixed_shape`` where set, else ``beta``."""
        if self.fixed_shape is None:
            return beta
        return self.fixed_shape.to(beta).expand(beta.shape[0], -1)

    def forward(self, z: torch.Tensor, beta: torch.Tensor, t: torch.Tensor) -> Decoded:
        """
        Args:
            z: (B, m, D) latent primitives; beta: (B, S) body shape; t: (B, n) normalised times.
        """
        B, m, _ = z.shape
        n = t.shape[1]
        J = self.cfg.num_joints
        beta = self.shape_input(beta)
        d, tau, R, offs = self.segments(z, beta)
        center = tau + d / 2
        logits = -(((t[:, None, :] - center[:, :, None]) / (d[:, :, None] / 2)) ** 2)  # (B, m, n)
        k = self.cfg.blend_top_k
        if 0 < k < m:  # decode, at each frame, only the k primitives of largest mask
            idx = logits.topk(k, dim=1).indices  # (B, k, n)
            logits = logits.gather(1, idx)
            zf, tau_f, R_f, offs_f = (at_frames(x, idx) for x in (z, tau, R, offs))
        else:
            k = m
            zf, tau_f, R_f, offs_f = (
                z[:, :, None].expand(-1, -1, n, -1),
                tau[:, :, None],
                R[:, :, None],
                offs[:, :, None],
            )
        local_t = t[:, None, :] - tau_f  # (B, k, n)
        if self.cfg.segment_time:  # in units of a default segment, so the low frequencies vary within one
            local_t = local_t * m
        inp = torch.cat(
            [zf, beta[:, None, None].expand(-1, k, n, -1), time_encoding(local_t, self.cfg.time_frequencies)], dim=-1
        )
        out = self.primitive(inp)  # (B, k, n, 6J + 3)
        pose = out[..., : 6 * J].reshape(B, k, n, J, 6) + self.identity6d
        tr = out[..., 6 * J :]
        # R_i: segment space -> input space, on the root orientation and the translation
        root = pose[..., 0, :].reshape(B, k, n, 2, 3)
        root = (R_f[:, :, :, None] @ root[..., None]).squeeze(-1).reshape(B, k, n, 6)
        pose = torch.cat([root[..., None, :], pose[..., 1:, :]], dim=-2)
        tr = (R_f @ tr[..., None]).squeeze(-1) + offs_f
        w = torch.softmax(logits, dim=1)
        pose6d = (w[..., None, None] * pose).sum(1)
        trans = (w[..., None] * tr).sum(1)
        return Decoded(pose6d, sixd_to_rotmat(pose6d), trans, pose, tr, logits.exp(), d, tau)


def at_frames(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Per-primitive values x (B, m, ...) picked per frame by idx (B, k, n) -> (B, k, n, ...)."""
    B, k, n = idx.shape
    rest = x.shape[2:]
    full = x[:, :, None].expand(B, x.shape[1], n, *rest)
    return full.gather(1, idx.reshape(B, k, n, *[1] * len(rest)).expand(B, k, n, *rest))


class MotionPrior(nn.Module):
    """Parametric encoder + implicit decoder (the stage-1 VAE)."""

    def __init__(self, cfg: PriorConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = ParametricEncoder(cfg)
        self.decoder = ImplicitDecoder(cfg)

    @staticmethod
    def sample(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Reparametrisation: z = mu + eps * sigma."""
        eps = torch.randn(mu.shape, dtype=mu.dtype, device=mu.device, generator=generator)
        return mu + eps * torch.exp(0.5 * logvar)

    def forward(self, pose6d, trans, t, beta, mask=None, t_out=None, sample: bool = True):
        """Encode and decode: -> (Decoded at ``t_out`` (default ``t``), mu, logvar)."""
        mu, logvar = self.encoder(pose6d, trans, t, mask)
        z = self.sample(mu, logvar) if sample else mu
        return self.decoder(z, beta, t if t_out is None else t_out), mu, logvar


def kl_standard_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma) || N(0, I)) summed over D, averaged over primitives and batch."""
    return (0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar).sum(-1)).mean()


def kl_gaussians(mu_p, logvar_p, mu_q, logvar_q, reduce: bool = True) -> torch.Tensor:
    """KL(N(mu_p, sigma_p) || N(mu_q, sigma_q)) summed over D, averaged over the rest (eq. 5);
    ``reduce=False``: averaged over primitives only, (B, m, D) -> (B,)."""
    vp, vq = logvar_p.exp(), logvar_q.exp()
    kl = 0.5 * (logvar_q - logvar_p + (vp + (mu_p - mu_q) ** 2) / vq - 1).sum(-1)
    return kl.mean() if reduce else kl.mean(-1)

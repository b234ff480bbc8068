"""The point-cloud encoder: a per-frame PointNet, then the same transformer as the parametric
encoder, giving m Gaussians in the prior's latent space (paper section 4.2).

For a prior in a canonical heading (:class:`primocap.model.config.Normalisation`), the encoder
also reads the window's frame (``PointEncoderConfig.heading``): a first pass over the clouds as
given predicts the heading, as a direction (cos h, sin h) and as an axis (cos 2h, sin 2h) whose
front/back ambiguity the capture resolves; a second pass over the clouds turned to that heading
predicts the latent codes and where the root's mean horizontal position lies from the clouds'
centre (with ``height``, for a prior with ``Normalisation.height_ref``, also the window's vertical
move). Front and back thus come from the data, and the latent codes from clouds in the same
canonical frame as the prior's."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from primocap.geometry.rotations import turn_about_z
from primocap.model.config import PriorConfig
from primocap.model.layers import SequenceToPrimitives


@dataclass(frozen=True)
class PointEncoderConfig:
    """PointNet sizes; the transformer sizes come from the prior's config."""

    widths: tuple[int, ...] = (64, 128, 128)
    """Shared per-point MLP widths; the last is the per-frame feature size."""
    max_points: int = 256
    """Points per frame fed to the encoder (a random subset of larger clouds)."""
    heading: bool = False
    """Also predict the window's heading and root centre (for a prior in a canonical heading)."""
    heading_points: int = 96
    """Points per frame read by the heading pass (a random subset)."""
    height: bool = False
    """With ``heading``, also predict the root's mean height relative to the prior's reference
    (for a prior with ``Normalisation.height_ref``)."""


class PointNet(nn.Module):
    """Shared per-point MLP + masked max pooling: (..., P, 3) -> (..., C). Permutation invariant."""

    def __init__(self, widths):
        super().__init__()
        layers, d = [], 3
        for i, w in enumerate(widths):
            layers.append(nn.Linear(d, w))
            if i < len(widths) - 1:
                layers.append(nn.GELU())
            d = w
        self.mlp = nn.Sequential(*layers)

    def forward(self, pts: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """pts (..., P, 3) normalised coordinates, mask (..., P) bool (True = valid point)."""
        f = self.mlp(pts)
        f = f.masked_fill(~mask[..., None], float("-inf")).amax(dim=-2)
        return torch.where(torch.isfinite(f), f, torch.zeros_like(f))  # frames with no points -> 0


FRAME_OUTPUTS = 6


class PointCloudEncoder(nn.Module):
    """Sequence of untracked clouds -> (mu', logvar') of the m latent primitives."""

    def __init__(self, cfg: PriorConfig, pcfg: PointEncoderConfig = PointEncoderConfig()):
        super().__init__()
        self.cfg, self.pcfg = cfg, pcfg
        self.pointnet = PointNet(pcfg.widths)
        self.seq = SequenceToPrimitives(pcfg.widths[-1], cfg)
        if pcfg.heading:  # cos h, sin h, cos 2h, sin 2h, root centre (x, y[, z]) from the pooled tokens
            self.frame_head = nn.Linear(cfg.d_model, FRAME_OUTPUTS + int(pcfg.height))
            if pcfg.height:
                with torch.no_grad():  # untrained, it puts the root at the reference height
                    self.frame_head.weight[FRAME_OUTPUTS:].zero_()
                    self.frame_head.bias[FRAME_OUTPUTS:].zero_()

    def forward(self, pts: torch.Tensor, pmask: torch.Tensor, t: torch.Tensor, fmask: torch.Tensor | None = None):
        """
        Args:
            pts: (B, n, P, 3) points, normalised like translations (centred, / trans_scale).
            pmask: (B, n, P) bool valid points; t: (B, n) normalised times; fmask: (B, n) valid frames.
        Returns:
            mu, logvar: (B, m, D).
        """
        return self.read(pts, pmask, t, fmask)[:2]

    def read(self, pts: torch.Tensor, pmask: torch.Tensor, t: torch.Tensor, fmask: torch.Tensor | None = None):
        """As :meth:`forward`, plus the frame outputs (B, 6), (B, 7) with ``height`` (zeros
        without ``heading``)."""
        y = self.seq.tokens(self.pointnet(pts, pmask), t, fmask)
        mu, logvar = self.seq.gaussians(y)
        if not self.pcfg.heading:
            return mu, logvar, y.new_zeros(y.shape[0], FRAME_OUTPUTS)
        return mu, logvar, self.frame_head(y.mean(1))

    def hypotheses(
        self,
        pts: torch.Tensor,
        pmask: torch.Tensor,
        t: torch.Tensor,
        fmask: torch.Tensor | None = None,
        gen: torch.Generator | None = None,
        readings: int = 2,
        turns: int = 1,
    ):
        """The front/back readings of each window (needs ``heading``).

        Args: as :meth:`forward`; the clouds centred horizontally. ``readings``: 2 (the predicted
            heading and the opposite one) or 4 (then also the two quarter turns between them).
            ``turns``: the heading is read from that many copies of the clouds, turned about the
            vertical by 2 pi k / ``turns`` (each its own random subset of points), each reading
            turned back and their mean taken (:func:`mean_heading_outputs`); 1: one reading.
        Returns:
            heading (B, R) radians (R = ``readings``: the predicted direction, it turned by pi,
            then by pi / 2 and 3 pi / 2); mu, logvar (B, R, m, D) of the clouds turned to each
            heading; centre (B, R, 3): the root's mean
            horizontal position relative to the clouds' centre, in the clouds' frame and units,
            and with ``height`` the window's vertical move (the centre's third entry in
            :meth:`Normalisation.window`), else 0.
        """
        if not self.pcfg.heading:
            raise ValueError("this point-cloud encoder does not predict the heading")
        if readings not in (2, 4):
            raise ValueError(f"readings must be 2 or 4, got {readings}")
        if turns < 1:
            raise ValueError(f"turns must be >= 1, got {turns}")
        outs, angles = [], []
        for k in range(turns):
            sub, smask = subsample_points(pts, pmask, self.pcfg.heading_points, gen)
            a = torch.full(pts.shape[:1], 2 * math.pi * k / turns, dtype=pts.dtype, device=pts.device)
            outs.append(self.read(sub if k == 0 else turn_about_z(sub, a), smask, t, fmask)[2])
            angles.append(a)
        h = heading_pair(mean_heading_outputs(torch.stack(outs, 1), torch.stack(angles, 1)))
        if readings == 4:
            h = torch.cat([h, h + 0.5 * math.pi], -1)
        mus, lvs, cs = [], [], []
        for k in range(readings):
            mu, lv, out = self.read(turn_about_z(pts, -h[:, k]), pmask, t, fmask)  # clouds -> canonical frame
            c = out[:, 4:7] if self.pcfg.height else torch.cat([out[:, 4:6], torch.zeros_like(out[:, :1])], -1)
            mus.append(mu), lvs.append(lv), cs.append(turn_about_z(c, h[:, k]))
        return h, torch.stack(mus, 1), torch.stack(lvs, 1), torch.stack(cs, 1)


def cloud_centre(pts: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The horizontal centre the encoder's clouds are taken relative to, in training and capture
    alike: the mean over frames that hold points of each frame's centroid, height zeroed.
    (B, n, P, 3), (B, n, P) -> (B, 3)."""
    w = mask.to(pts.dtype)[..., None]
    c = (pts * w).sum(2) / w.sum(2).clamp_min(1)  # (B, n, 3)
    valid = mask.any(-1).to(pts.dtype)[..., None]
    c = (c * valid).sum(1) / valid.sum(1).clamp_min(1)
    return c * torch.tensor([1.0, 1.0, 0.0], dtype=pts.dtype)


def heading_pair(out: torch.Tensor) -> torch.Tensor:
    """Frame outputs (B, >= 4) -> (B, 2) headings: the axis angle (from cos 2h, sin 2h) on the side
    nearer the predicted direction (cos h, sin h), then the opposite one."""
    axis = 0.5 * torch.atan2(out[:, 3], out[:, 2])
    front = torch.atan2(out[:, 1], out[:, 0])
    h = torch.where(torch.cos(front - axis) >= 0, axis, axis + math.pi)
    return torch.stack([h, h + math.pi], -1)


def mean_heading_outputs(out: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Frame outputs (B, K, >= 4) read from clouds turned by ``angles`` (B, K) radians -> (B, 4):
    each reading's direction (cos h, sin h) turned back by its angle and its axis (cos 2h, sin 2h)
    by twice it, averaged over the K readings (K = 1: the reading as it is)."""
    if out.shape[1] == 1:
        return out[:, 0, :4]
    c, s = torch.cos(angles), torch.sin(angles)
    c2, s2 = torch.cos(2 * angles), torch.sin(2 * angles)
    x, y, x2, y2 = out[..., 0], out[..., 1], out[..., 2], out[..., 3]
    back = torch.stack([c * x + s * y, c * y - s * x, c2 * x2 + s2 * y2, c2 * y2 - s2 * x2], -1)
    return back.mean(1)


def heading_targets(h: torch.Tensor) -> torch.Tensor:
    """(B,) headings -> (B, 4) the targets (cos h, sin h, cos 2h, sin 2h) of the frame outputs."""
    return torch.stack([torch.cos(h), torch.sin(h), torch.cos(2 * h), torch.sin(2 * h)], -1)


def subsample_points(pts: torch.Tensor, pmask: torch.Tensor, k: int, gen: torch.Generator | None = None):
    """At most ``k`` points per frame, valid ones first, in random order: (B, n, P, 3), (B, n, P) ->
    (B, n, min(P, k), 3), (B, n, min(P, k))."""
    if pts.shape[2] <= k:
        return pts, pmask
    key = (~pmask).float() + torch.rand(pmask.shape, generator=gen) * 0.5
    order = torch.argsort(key, dim=2)[..., :k]
    return torch.gather(pts, 2, order[..., None].expand(*order.shape, 3)), torch.gather(pmask, 2, order)

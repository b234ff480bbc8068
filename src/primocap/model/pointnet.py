"""The point-cloud encoder: a per-frame PointNet, then the same transformer as the parametric
encoder, giving m Gaussians in the prior's latent space (paper section 4.2)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from primocap.model.config import PriorConfig
from primocap.model.layers import SequenceToPrimitives


@dataclass(frozen=True)
class PointEncoderConfig:
    """PointNet sizes; the transformer sizes come from the prior's config."""

    widths: tuple[int, ...] = (64, 128, 128)
    """Shared per-point MLP widths; the last is the per-frame feature size."""
    max_points: int = 256
    """Points per frame fed to the encoder (a random subset of larger clouds)."""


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


class PointCloudEncoder(nn.Module):
    """Sequence of untracked clouds -> (mu', logvar') of the m latent primitives."""

    def __init__(self, cfg: PriorConfig, pcfg: PointEncoderConfig = PointEncoderConfig()):
        super().__init__()
        self.cfg, self.pcfg = cfg, pcfg
        self.pointnet = PointNet(pcfg.widths)
        self.seq = SequenceToPrimitives(pcfg.widths[-1], cfg)

    def forward(self, pts: torch.Tensor, pmask: torch.Tensor, t: torch.Tensor, fmask: torch.Tensor | None = None):
        """
        Args:
            pts: (B, n, P, 3) points, normalised like translations (centred, / trans_scale).
            pmask: (B, n, P) bool valid points; t: (B, n) normalised times; fmask: (B, n) valid frames.
        Returns:
            mu, logvar: (B, m, D).
        """
        return self.seq(self.pointnet(pts, pmask), t, fmask)

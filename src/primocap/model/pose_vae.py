"""A VPoser-style per-frame pose prior (the `perframe-slerp` baseline's static prior).

An MLP VAE over the 6D local rotations of the modelled joints *except the root* (global
orientation and translation are fitted separately, as VPoser does).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from primocap.geometry.rotations import sixd_to_rotmat
from primocap.model.layers import mlp


@dataclass(frozen=True)
class PoseVAEConfig:
    num_joints: int = 20
    """Modelled joints without the root."""
    latent_dim: int = 32
    hidden: int = 512


class PoseVAE(nn.Module):
    def __init__(self, cfg: PoseVAEConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.num_joints * 6
        self.enc = mlp([d, cfg.hidden, cfg.hidden, 2 * cfg.latent_dim])
        self.dec = mlp([cfg.latent_dim, cfg.hidden, cfg.hidden, d], 0.1)
        self.register_buffer(
            "identity6d", torch.tensor([1.0, 0, 0, 0, 1.0, 0]).repeat(cfg.num_joints), persistent=False
        )

    def encode(self, pose6d: torch.Tensor):
        """(..., J, 6) -> mu, logvar (..., L)."""
        mu, lv = self.enc(pose6d.flatten(-2)).chunk(2, -1)
        return mu, lv.clamp(-12, 6)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(..., L) -> (..., J, 3, 3) rotations."""
        x = self.dec(z) + self.identity6d
        return sixd_to_rotmat(x.reshape(*z.shape[:-1], self.cfg.num_joints, 6))

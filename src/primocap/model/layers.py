"""Building blocks: time encoding, the transformer set-to-m-tokens encoder, MLPs."""

from __future__ import annotations

import math

import torch
from torch import nn


def time_encoding(t: torch.Tensor, num_freq: int) -> torch.Tensor:
    """Sinusoidal encoding of normalised time: (...,) -> (..., 1 + 2 * num_freq).

    Frequencies 2^k * pi for k < num_freq; the raw time is kept as the first feature.
    """
    freqs = (2.0 ** torch.arange(num_freq, device=t.device, dtype=t.dtype)) * math.pi
    a = t[..., None] * freqs
    return torch.cat([t[..., None], torch.sin(a), torch.cos(a)], dim=-1)


def mlp(dims: list[int], out_init_scale: float | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    if out_init_scale is not None:
        with torch.no_grad():
            layers[-1].weight.mul_(out_init_scale)
            layers[-1].bias.zero_()
    return nn.Sequential(*layers)


def query_time_bias(t: torch.Tensor, m: int) -> torch.Tensor:
    """Additive cross-attention logits tying query i to its default segment [i/m, (i+1)/m].

    t (B, n) normalised times -> (B, m, n): -((t - (i + 1/2)/m) * m)^2.
    """
    c = (torch.arange(m, device=t.device, dtype=t.dtype) + 0.5) / m
    return -(((t[:, None, :] - c[None, :, None]) * m) ** 2)


class SequenceToPrimitives(nn.Module):
    """Transformer seq2seq: n per-frame embeddings (with time) -> m Gaussian tokens.

    A transformer encoder runs over the frames (a padding mask handles ragged batches); a
    transformer decoder with m learned queries cross-attends to them; each output token is read
    as (mu_i, log sigma_i^2) of a D-dimensional Gaussian. Sizes and options come from a
    :class:`primocap.model.config.PriorConfig` (``query_time_bias``, ``encoder_norm``,
    ``absolute_time_frequencies``); ``layers``: the transformer encoder's depth (None:
    ``cfg.encoder_layers``).
    """

    def __init__(self, d_in: int, cfg, layers: int | None = None):
        super().__init__()
        self.num_freq = cfg.absolute_time_frequencies
        self.m, self.heads, self.time_bias = cfg.num_primitives, cfg.num_heads, cfg.query_time_bias
        d = cfg.d_model
        self.embed = nn.Linear(d_in + 1 + 2 * self.num_freq, d)
        enc = nn.TransformerEncoderLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True)
        norm = nn.LayerNorm(d) if cfg.encoder_norm else None
        layers = cfg.encoder_layers if layers is None else layers
        self.encoder = nn.TransformerEncoder(enc, layers, norm=norm, enable_nested_tensor=False)
        dec = nn.TransformerDecoderLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(dec, cfg.decoder_layers)
        self.queries = nn.Parameter(torch.randn(cfg.num_primitives, d) * 0.02)
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 2 * cfg.latent_dim)
        with torch.no_grad():  # start with informative codes (sigma ~ 0.14), not pure noise
            self.head.bias[cfg.latent_dim :].fill_(-4.0)

    def forward(self, feats: torch.Tensor, t: torch.Tensor, mask: torch.Tensor | None = None):
        """
        Args:
            feats: (B, n, d_in) per-frame features (already embedded by a perceptron or PointNet).
            t: (B, n) normalised timestamps in [0, 1].
            mask: (B, n) bool, True for valid frames (None: all valid).
        Returns:
            mu, logvar: (B, m, D).
        """
        return self.gaussians(self.tokens(feats, t, mask))

    def gaussians(self, y: torch.Tensor):
        """Output tokens (B, m, d_model) -> mu, logvar (B, m, D)."""
        mu, logvar = self.head(y).chunk(2, dim=-1)
        return mu, logvar.clamp(-12, 6)

    def tokens(self, feats: torch.Tensor, t: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The m normalised output tokens (B, m, d_model), before they are read as Gaussians."""
        x = self.embed(torch.cat([feats, time_encoding(t, self.num_freq)], dim=-1))
        pad = None if mask is None else ~mask
        mem = self.encoder(x, src_key_padding_mask=pad)
        q = self.queries.expand(x.shape[0], -1, -1)
        bias = None
        if self.time_bias:
            bias = query_time_bias(t, self.m).to(x.dtype)
            if pad is not None:  # padded frames are masked by the (float) bias, not a second mask
                bias = bias.masked_fill(pad[:, None, :], float("-inf"))
                pad = None
            bias = bias.repeat_interleave(self.heads, dim=0)  # (B * heads, m, n)
        return self.norm(self.decoder(q, mem, memory_mask=bias, memory_key_padding_mask=pad))

"""Typed configuration of the motion prior, with named presets."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch

from primocap.geometry.rotations import rotation_z, window_heading


@dataclass(frozen=True)
class PriorConfig:
    """Sizes of the motion prior (paper section 4 / 5.1)."""

    num_primitives: int = 8
    """m: number of latent primitives per sequence."""
    latent_dim: int = 256
    """D: dimension of each latent primitive z_i."""
    d_model: int = 256
    """Width of the transformer encoder/decoder."""
    num_heads: int = 4
    encoder_layers: int = 3
    """Transformer encoder layers over the input frames."""
    decoder_layers: int = 3
    """Transformer decoder layers producing the m primitive tokens."""
    motion_encoder_layers: int | None = None
    """Transformer encoder layers of the prior's own (motion) encoder over its frames (None:
    ``encoder_layers``; the point-cloud encoder keeps ``encoder_layers``)."""
    ff_dim: int = 512
    dropout: float = 0.0
    primitive_hidden: int = 512
    """Hidden width of the primitive MLP (z_i, beta, t - tau_i) -> pose, translation."""
    primitive_layers: int = 3
    segment_hidden: int = 256
    """Hidden width of the segment MLP (z_i, beta) -> duration d_i, rigid transform R_i."""
    time_frequencies: int = 8
    """Sinusoidal encoding of time with frequencies 2^k * pi, k < this."""
    fixed_segments: bool = False
    """Ablation: fixed durations d_i = 1/m instead of learned ones."""
    query_time_bias: bool = False
    """Tie decoder query i to its default segment: cross-attention logits get -((t - (i + 1/2)/m) m)^2."""
    encoder_norm: bool = False
    """A final LayerNorm on the frame encoder's output (before cross-attention)."""
    encoder_time_frequencies: int | None = None
    """Frequencies of the encoders' absolute-time encoding (None: ``time_frequencies``)."""
    segment_time: bool = False
    """Encode the decoder's local time t - tau_i in units of a default segment (times m)."""
    blend_top_k: int = 0
    """Decode and blend, at each frame, only the k primitives of largest mask (0: all m, as in the
    paper). The others' weights are dropped: with segments of the default length, the primitives
    beyond a frame's 4 of largest mask weigh less than 1e-6 together (``tests/test_model.py``),
    and the decoder's cost falls by about m / k."""
    height_gain: float = 1.0
    """Gain on the normalised root height the motion encoder reads: a window's vertical swing
    is a few hundredths of the 2 m translation scale, a feature its first layer barely weighs
    (``train prior --init`` may change it, the layer's weights divided by the ratio: the same
    function, a faster-moving feature)."""
    num_joints: int = 21
    """Modelled joints (set from the body model)."""
    shape_dim: int = 6
    """Body-shape vector length (set from the body model)."""

    @property
    def frame_dim(self) -> int:
        return self.num_joints * 6 + 3

    @property
    def motion_layers(self) -> int:
        return self.encoder_layers if self.motion_encoder_layers is None else self.motion_encoder_layers

    @property
    def absolute_time_frequencies(self) -> int:
        return self.time_frequencies if self.encoder_time_frequencies is None else self.encoder_time_frequencies


def with_defaults(config: dict) -> dict:
    """A checkpoint's config dict with the fields it predates at their defaults (which keep the
    behaviour of the code that wrote it), so that it compares with ``asdict`` of a config."""
    return {f.name: f.default for f in fields(PriorConfig)} | config


DECODING_FIELDS = ("blend_top_k",)
"""PriorConfig fields that change how a prior decodes but not its weights (``train prior --init``
may change them)."""
TRAINING_FIELDS = ("dropout",)
"""PriorConfig fields that change training only, not the weights (``train prior --init`` may
change them)."""
RESCALABLE_FIELDS = ("height_gain",)
"""PriorConfig fields that ``train prior --init`` may change, the weights rescaled so that the
model starts from the checkpoint's function (:func:`primocap.model.checkpoint.regain_height`)."""
GROWABLE_FIELDS = ("primitive_hidden", "motion_encoder_layers")
"""PriorConfig sizes that ``train prior --init`` may grow (never shrink), so that the grown model
starts from the checkpoint's function: the primitive MLP's width (the checkpoint's units kept, the
new ones entering with zero outgoing weights: :func:`primocap.model.checkpoint.widen_mlp`) and the
motion encoder's depth (new layers after the checkpoint's, each starting as the identity:
:func:`primocap.model.checkpoint.deepen_encoder`)."""

# primitives anchored in time (the recipe of the trained presets; all off reproduces the first prior)
ANCHORED = dict(
    query_time_bias=True, encoder_norm=True, encoder_time_frequencies=6, segment_time=True, time_frequencies=6
)
_CPU = dict(
    latent_dim=64,
    d_model=128,
    num_heads=4,
    encoder_layers=2,
    decoder_layers=2,
    ff_dim=256,
    primitive_hidden=256,
    primitive_layers=3,
    segment_hidden=128,
    dropout=0.1,
    **ANCHORED,
)


PRESETS: dict[str, PriorConfig] = {
    # the paper's sizes: m = 8 primitives of D = 256
    "paper": PriorConfig(dropout=0.1, **ANCHORED),
    # trains on two CPU cores (the shipped prior)
    "cpu": PriorConfig(**_CPU),
    # twice the primitives at half the code size (primitives of 0.25 s on 4 s windows)
    "cpu-m16": PriorConfig(**_CPU | {"num_primitives": 16, "latent_dim": 32, "blend_top_k": 4}),
    # the first shipped prior's architecture (no time anchoring, no dropout)
    "cpu-v1": PriorConfig(
        **{**_CPU, "dropout": 0.0, **{k: PriorConfig.__dataclass_fields__[k].default for k in ANCHORED}}
    ),
    # tiny, for tests
    "tiny": PriorConfig(
        num_primitives=4,
        latent_dim=8,
        d_model=32,
        num_heads=2,
        encoder_layers=1,
        decoder_layers=1,
        ff_dim=32,
        primitive_hidden=32,
        primitive_layers=2,
        segment_hidden=16,
        **ANCHORED | {"encoder_time_frequencies": 3, "time_frequencies": 4},
    ),
    # Fig. 5 ablations (at CPU scale): one code of 4x the size vs 4 primitives, learned vs fixed segments
    "ablation-m1": PriorConfig(**_CPU | {"num_primitives": 1, "latent_dim": 256}),
    "ablation-m4": PriorConfig(**_CPU | {"num_primitives": 4}),
    "ablation-m4-fixed": PriorConfig(**_CPU | {"num_primitives": 4, "fixed_segments": True}),
}


def preset(name: str, **overrides) -> PriorConfig:
    from primocap.errors import PrimocapError

    if name not in PRESETS:
        raise PrimocapError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


@dataclass(frozen=True)
class Normalisation:
    """How motions are normalised for the prior (stored in checkpoints).

    Time: each window is mapped to [0, 1] (``t_norm = (t - t0) / duration``).
    Translation: the window's mean horizontal root position is subtracted, then everything is
    divided by ``trans_scale`` metres. Heights keep their absolute value unless ``height_ref`` is
    set: then the window is moved up or down so that its mean root height is ``height_ref`` metres,
    and the move is carried outside the latent code in the centre's third entry, so that a clip
    from a skeleton whose root sits higher or lower (or a crouch) is in the training range.
    Heading (``canonical_heading``): the window is turned about the vertical so that its mean
    root heading (:func:`primocap.geometry.rotations.window_heading`) is zero; the turn is
    carried outside the latent code, like the horizontal centre.
    """

    trans_scale: float = 2.0
    canonical_heading: bool = False
    window_min_s: float = 3.0
    window_max_s: float = 5.0
    frames: int = 100
    height_ref: float | None = None
    extra: dict = field(default_factory=dict)

    def with_windows(self, window_s: tuple[float, float] | None) -> Normalisation:
        """This normalisation with windows of ``window_s`` = (MIN, MAX) seconds (None: as it is)."""
        if window_s is None:
            return self
        if not 0.0 < window_s[0] <= window_s[1]:
            from primocap.errors import PrimocapError

            raise PrimocapError(f"--window-s must be MIN MAX seconds with 0 < MIN <= MAX, got {window_s}")
        return replace(self, window_min_s=window_s[0], window_max_s=window_s[1])

    def window(self, root: torch.Tensor, trans: torch.Tensor):
        """Normalise one window: root rotations (n, 3, 3) and translations (n, 3) metres ->
        (root (n, 3, 3), normalised translations (n, 3), centre (3,), heading ()) with
        ``trans = R_z(heading) @ (normalised * trans_scale) + centre`` and the root turned alike."""
        z = trans.new_zeros(1) if self.height_ref is None else trans[:, 2:].mean(0) - self.height_ref
        center = torch.cat([trans[:, :2].mean(0), z])
        trn = (trans - center) / self.trans_scale
        h = trans.new_zeros(())
        if self.canonical_heading:
            h = window_heading(root)
            Rh = rotation_z(-h)
            root, trn = Rh @ root, trn @ Rh.T
        return root, trn, center, h

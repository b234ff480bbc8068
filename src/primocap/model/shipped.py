"""The weights that ship inside the package (``primocap/assets``), with their licence notes."""

from __future__ import annotations

from pathlib import Path

from primocap.errors import PrimocapError

ASSETS = Path(__file__).resolve().parent.parent / "assets"
PRIOR = "prior_anny.safetensors"
"""The motion prior (``cpu-m16`` with a 512-wide primitive MLP: 16 primitives, canonical heading,
time-anchored primitives):
``evaluate prior``, ``train --init``."""
ENCODER = "pointcloud_encoder_anny.safetensors"
"""The point-cloud encoder (stage 2), trained into :data:`CAPTURE_PRIOR`'s latent space; it also
reads each window's heading, horizontal centre and root height."""
CAPTURE_PRIOR = PRIOR
"""The prior whose latent space the shipped encoder maps into: capture, the benchmark and the demo
decode the encoder's codes with it. While an encoder is being trained into a newer prior, a copy
of the older one ships under its own name here; now (encoder leg 51 into run 42) :data:`PRIOR`
itself."""


def asset_path(name: str) -> Path:
    p = ASSETS / name
    if not p.exists():
        raise PrimocapError(
            f"the shipped file {name} is missing from the installation",
            p,
            hint="reinstall primocap, or pass your own checkpoint (--checkpoint / --encoder / --pose-vae)",
        )
    return p


def shipped_prior_path() -> Path:
    return asset_path(PRIOR)


def shipped_encoder_path() -> Path:
    return asset_path(ENCODER)


def shipped_capture_prior_path() -> Path:
    return asset_path(CAPTURE_PRIOR)

"""The weights that ship inside the package (``primocap/assets``), with their licence notes."""

from __future__ import annotations

from pathlib import Path

from primocap.errors import PrimocapError

ASSETS = Path(__file__).resolve().parent.parent / "assets"
PRIOR = "prior_anny.safetensors"
"""The motion prior (``cpu-m16``: 16 primitives, canonical heading, time-anchored primitives):
``evaluate prior``, ``train --init``."""
ENCODER = "pointcloud_encoder_anny.safetensors"
CAPTURE_PRIOR = "prior_anny_m8.safetensors"
"""The prior whose latent space the shipped point-cloud encoder was trained into (stage 2; the
``cpu`` preset, m = 8): capture, the benchmark and the demo decode the encoder's codes with it,
until an encoder is trained into :data:`PRIOR`."""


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

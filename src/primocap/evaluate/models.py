"""The trained models a capture needs, loaded in one place (CLI, benchmark, demo, benchmark scripts)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from primocap.body.registry import BodyArgs
from primocap.errors import PrimocapError


@dataclass
class Models:
    """A motion prior, the point-cloud encoder trained into its latent space, the prior's
    normalisation, the bodies (decimated for fitting, full for reporting) and the baselines' models."""

    prior: object
    encoder: object
    norm: object
    pose_vae: object | None
    body: object
    body_full: object
    single_code: object | None = None
    """The m = 1 prior of the single-code baseline (None: that method is unavailable)."""
    licence: str = ""
    """The prior's licence note (written into results)."""
    single_norm: object | None = None
    """The single-code prior's own normalisation (None: the prior's)."""

    def capture(self, seq, settings, t_out, progress: bool = True, single_code: bool = False, floor=None):
        """:func:`primocap.capture.capture.capture` of ``seq`` with these models (``single_code``:
        with the m = 1 prior and no encoder, the single-code baseline; ``floor``: the ground plane,
        see ``capture``) -> CaptureResult."""
        from primocap.capture.capture import capture

        prior, encoder, norm = self.prior, self.encoder, self.norm
        if single_code:
            if self.single_code is None:
                raise PrimocapError("single-code needs an m = 1 prior (--single-code CKPT)")
            prior, encoder = self.single_code, None
            norm = self.norm if self.single_norm is None else self.single_norm
        return capture(
            seq, prior, encoder, norm, self.body, self.body_full, settings, t_out, progress=progress, floor=floor
        )


def load_models(
    prior: Path | None = None,
    encoder: Path | None = None,
    pose_vae: Path | None | bool = False,
    single_code: Path | None | bool = False,
    body: BodyArgs | None = None,
) -> Models:
    """Load the models of a capture: the shipped ones where a path is None.

    ``pose_vae`` / ``single_code``: False to skip the baseline's model, None for the shipped one.
    Refuses an encoder trained into another prior's latent space (when its checkpoint names the
    prior's SHA-256); each prior keeps its own normalisation. ``body``: the
    body the models were trained on (default Anny, the shipped models' body); every model's
    checkpoint must name it.
    """
    from primocap.model.checkpoint import file_sha256, load_encoder, load_prior
    from primocap.model.config import Normalisation
    from primocap.model.shipped import asset_path, shipped_capture_prior_path, shipped_encoder_path

    body_args = body or BodyArgs()
    if body_args.body != "anny" and None in (prior, encoder, pose_vae, single_code):
        raise PrimocapError(
            f"the shipped models are on Anny; --body {body_args.body} needs models trained on it",
            hint="pass --checkpoint and --encoder (and the baselines' models), trained with the same --body",
        )
    body, body_full = body_args.load_body("decimated"), body_args.load_body("full")
    prior_path = Path(prior) if prior is not None else shipped_capture_prior_path()
    encoder_path = Path(encoder) if encoder is not None else shipped_encoder_path()
    model, meta = load_prior(prior_path, body)
    enc, emeta = load_encoder(encoder_path, body)
    want = emeta.get("prior_sha256")
    if want is not None and want != file_sha256(prior_path):
        raise PrimocapError(
            f"the point-cloud encoder {encoder_path} was trained into another prior's latent space than {prior_path}",
            encoder_path,
            hint="pass the prior it was trained with (--checkpoint), or train an encoder for this prior (primocap train mapping)",
        )
    pv = None
    if pose_vae is not False:
        from primocap.train.pose_vae import load_pose_vae

        pv, _ = load_pose_vae(pose_vae or asset_path("pose_vae_anny.safetensors"), body)
    single, single_norm = None, None
    if single_code is not False:
        path = single_code or asset_path("prior_single_code_anny.safetensors")
        single, smeta = load_prior(path, body)
        single_norm = Normalisation(**smeta["normalisation"])
    return Models(
        model,
        enc,
        Normalisation(**meta["normalisation"]),
        pv,
        body,
        body_full,
        single,
        meta.get("licence", ""),
        single_norm,
    )

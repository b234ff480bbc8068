"""The weights that ship in the package load strictly, match the Anny body, and capture."""

import numpy as np
import pytest
import torch

from primocap.model.checkpoint import load_encoder, load_prior
from primocap.model.shipped import ASSETS, shipped_capture_prior_path, shipped_encoder_path
from primocap.train.pose_vae import load_pose_vae


def test_shipped_models_load_and_capture(anny_decimated, anny_full):
    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.metrics import vertex_error_mm
    from primocap.model.config import Normalisation

    prior, meta = load_prior(shipped_capture_prior_path(), anny_decimated)
    enc, emeta = load_encoder(shipped_encoder_path(), anny_decimated)
    load_pose_vae(ASSETS / "pose_vae_anny.safetensors", anny_decimated)
    assert "CC-BY-NC-4.0" in meta["licence"] and "CC-BY-NC-4.0" in emeta["licence"]
    assert (ASSETS / "LICENCE-weights.md").exists() and (ASSETS / "samples" / "LICENCE.md").exists()
    motion = load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_full)
    seq, gt = synthesize(motion, anny_full, SynthSettings(points=200, fps=10, duration=1.5, seed=0))
    res = capture(
        seq,
        prior,
        enc,
        Normalisation(**meta["normalisation"]),
        anny_decimated,
        anny_full,
        CaptureSettings(iters=5, refine_iters=5),
        gt["timestamps"],
        progress=False,
    )
    assert np.isfinite(res.chamfer_mm) and res.chamfer_mm <= res.chamfer_mm_init + 1.0
    assert res.rotations.shape == (len(res.timestamps), anny_full.num_joints, 3, 3)
    # absolute bounds, about 1.5 times what the shipped pair gives here
    with torch.no_grad():
        V = anny_full(torch.as_tensor(res.shape)[None], torch.as_tensor(res.rotations), torch.as_tensor(res.trans))
    assert res.chamfer_mm < 80.0
    assert vertex_error_mm(V.vertices, torch.as_tensor(gt["vertices"])) < 200.0


def test_load_models_refuses_an_encoder_of_another_prior(tmp_path):
    """An encoder names the SHA-256 of the prior it was trained into; load_models checks it."""

    from primocap.errors import PrimocapError
    from primocap.evaluate.models import load_models
    from primocap.model.checkpoint import file_sha256, read_checkpoint, save_checkpoint

    meta, _ = read_checkpoint(shipped_encoder_path())
    enc, _ = load_encoder(shipped_encoder_path())
    save_checkpoint(tmp_path / "other.safetensors", enc, dict(meta, prior_sha256="0" * 64))
    with pytest.raises(PrimocapError, match="another prior's latent space"):
        load_models(encoder=tmp_path / "other.safetensors")
    save_checkpoint(
        tmp_path / "same.safetensors", enc, dict(meta, prior_sha256=file_sha256(shipped_capture_prior_path()))
    )
    m = load_models(encoder=tmp_path / "same.safetensors")
    assert m.pose_vae is None and m.single_code is None and "CC-BY-NC-4.0" in m.licence


def _held(motion, rotations, trans, frames: int = 135):
    """``motion`` (its body and shape) holding one pose (``rotations`` (J, 3, 3), ``trans``
    (3,)) for ``frames`` frames at 30 fps (4.5 s)."""
    from dataclasses import replace

    return replace(
        motion,
        timestamps=np.arange(frames) / 30.0,
        rotations=np.repeat(np.asarray(rotations, np.float32)[None], frames, 0),
        trans=np.repeat(np.asarray(trans, np.float32)[None], frames, 0),
    )


def _held_root_error_deg(rotations, trans) -> float:
    """Mean root-orientation error (degrees) of the default capture of one pose (``rotations``
    (J, 3, 3), ``trans`` (3,)) held for 4.5 s, seen as 1000 points at 10 fps, shipped models."""

    import roma

    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.models import load_models

    m = load_models()
    held = _held(load_motion_any(ASSETS / "samples" / "01_03.bvh", m.body_full), rotations, trans)
    seq, gt = synthesize(held, m.body_full, SynthSettings(points=1000, fps=10, duration=4.0, seed=0))
    r = capture(
        seq, m.prior, m.encoder, m.norm, m.body, m.body_full, CaptureSettings(), gt["timestamps"], progress=False
    )
    err = roma.rotmat_geodesic_distance(
        torch.as_tensor(r.rotations[:, 0]).float(), torch.as_tensor(gt["rotations"][:, 0]).float()
    )
    return float(err.mean()) * 57.2958


@pytest.mark.slow
@pytest.mark.parametrize("calibration", [False, True], ids=["first-pose", "calibration-t-pose"])
def test_shipped_models_face_a_person_standing_still_the_right_way(anny_full, calibration):
    """The sample clip (CMU skeleton, not a training source) with its first pose held for 4 s,
    1000 points at 10 fps, default capture: the body faces the right way (root within 30 deg).
    Its first pose, or the file's calibration frame before it (the CMU skeleton's T-pose,
    facing another way), which reading the clip leaves out."""
    from primocap.data.load import load_motion_any

    motion = load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_full, drop_calibration=not calibration)
    assert _held_root_error_deg(motion.rotations[0], motion.trans[0]) < 30


@pytest.mark.slow
def test_shipped_models_face_a_t_pose_the_right_way(anny_full):
    """Anny's rest pose (every joint's local rotation the identity: arms out) held for 4 s, turned
    by 2 rad about the vertical, on the sample clip's first root position: the body faces the
    right way (root within 30 deg)."""
    from primocap.data.load import load_motion_any
    from primocap.geometry.rotations import rotation_z

    motion = load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_full)
    rest = np.repeat(np.eye(3, dtype=np.float32)[None], motion.rotations.shape[1], 0)
    rest[0] = rotation_z(torch.tensor(2.0)).numpy()
    assert _held_root_error_deg(rest, motion.trans[0]) < 30


@pytest.mark.slow
@pytest.mark.parametrize("u", [0.2, 0.8])
def test_encoder_alone_reads_the_height_of_a_short_and_a_tall_person(u):
    """The sample clip's first pose (CMU skeleton, standing) held for 4 s by a person of about
    1.34 m (u = 0.2 of Anny's height range) and one of about 1.93 m (0.8), 1000 points at 10 fps:
    the encoder alone's body with the shape read (``shape_candidates``, no fit) is within 10 cm of
    their height, where the mean body (1.64 m) is 30 cm off. (On the clip's climbing and crouched
    windows the read also makes up for the decoded pose's errors: docs/experiments.md.)"""
    from dataclasses import replace

    from primocap.capture.capture import CaptureSettings, capture
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.models import load_models

    m = load_models()
    truth = m.body_full.height_shape(u)
    motion = replace(load_motion_any(ASSETS / "samples" / "01_03.bvh", m.body_full), shape=truth.numpy())
    held = _held(motion, motion.rotations[0], motion.trans[0])
    seq, gt = synthesize(held, m.body_full, SynthSettings(points=1000, fps=10, duration=4.0, seed=0))
    s = CaptureSettings(iters=0, refine_iters=0, shape_candidates=9)
    r = capture(seq, m.prior, m.encoder, m.norm, m.body, m.body_full, s, gt["timestamps"], progress=False)
    with torch.no_grad():
        got, tall = m.body_full.height(torch.stack([torch.as_tensor(r.shape), truth]))
    assert abs(float(got - tall)) < 0.1, (float(got), float(tall))


@pytest.mark.slow
def test_capture_fits_the_demo_clips_missed_turn_again():
    """The demo's input (the sample clip's first 4 s, 300 points from 3 views at 10 fps): from
    2.9 s the person turns back while climbing and the window's fit stays in a local minimum
    there (213 mm per-vertex after 2.7 s, 87 mm overall, without patches). The patch over that
    stretch fits it (37 and 29 mm when written), and the frames before it stay the first fit's."""
    import dataclasses
    from dataclasses import replace

    from primocap.capture.capture import CaptureSettings
    from primocap.cli import DemoCmd
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.demo import SAMPLE_CLIP
    from primocap.evaluate.metrics import vertex_error_mm
    from primocap.evaluate.models import load_models

    demo = {f.name: f.default for f in dataclasses.fields(DemoCmd) if f.default is not dataclasses.MISSING}
    m = load_models()
    motion = load_motion_any(ASSETS / "samples" / SAMPLE_CLIP, m.body_full)
    synth = SynthSettings(demo["points"], demo["fps"], 0.0, demo["duration"], views=demo["views"], seed=0)
    seq, gt = synthesize(motion, m.body_full, synth)
    res = m.capture(seq, CaptureSettings(), gt["timestamps"], progress=False)
    assert res.patches.shape == (1, 3)
    a, b, gain = res.patches[0]
    assert 2.5 <= a <= 3.0 and b == pytest.approx(seq.timestamps[-1]) and gain >= CaptureSettings.patch_gain
    with torch.no_grad():
        V = m.body_full(torch.as_tensor(res.shape)[None], torch.as_tensor(res.rotations), torch.as_tensor(res.trans))
    e = vertex_error_mm(V.vertices, torch.as_tensor(gt["vertices"], dtype=torch.float32), per_frame=True)
    late = gt["timestamps"] >= 2.7
    assert e[late].mean() < 60 and e.mean() < 40
    early = gt["timestamps"] < a - 1e-6  # before the patch: the first fit, as without patches
    off = m.capture(seq, replace(CaptureSettings(), patch_ratio=0.0), gt["timestamps"][early], progress=False)
    assert off.patches.shape == (0, 3)
    np.testing.assert_allclose(res.rotations[early], off.rotations, atol=1e-5)


def test_shipped_prior_loads_and_decodes(anny_decimated):
    """The prior `evaluate prior` and `train --init` use (cpu-m16, top-4 blend) loads strictly,
    carries its licence and auto-encodes a window of the sample clip to finite poses."""
    from primocap.model.shipped import shipped_prior_path

    prior, meta = load_prior(shipped_prior_path(), anny_decimated)
    assert (prior.cfg.num_primitives, prior.cfg.latent_dim, prior.cfg.blend_top_k) == (16, 32, 4)
    assert "CC-BY-NC-4.0" in meta["licence"]
    n = 64
    with torch.no_grad():
        mu, _ = prior.encoder(
            torch.zeros(1, n, prior.cfg.num_joints, 6) + prior.decoder.identity6d,
            torch.zeros(1, n, 3),
            torch.linspace(0, 1, n)[None],
        )
        dec = prior.decoder(mu, torch.zeros(1, prior.cfg.shape_dim), torch.linspace(0, 1, n)[None])
    assert torch.isfinite(dec.pose6d).all() and dec.seg_pose6d.shape[1] == 4


@pytest.mark.slow
def test_shipped_prior_holds_the_sample_clip_better_with_fitted_codes(anny_decimated):
    """On the shipped sample clip (another skeleton than the training data's), 25 steps of
    fitting the codes take a quarter off the shipped prior's 4 s auto-encoding error (global;
    measured 120 -> 70 mm) and a tenth off its local error (52 -> 41 mm)."""
    from primocap.data.load import load_motion_any
    from primocap.evaluate.prior_eval import evaluate_prior
    from primocap.model.shipped import ASSETS, shipped_prior_path

    prior, meta = load_prior(shipped_prior_path(), anny_decimated)
    with pytest.warns(UserWarning, match="calibration"):
        m = load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_decimated)
    plain, fitted = (
        evaluate_prior(prior, meta, [m], anny_decimated, durations=(4.0,), max_windows=2, fit_steps=k) for k in (0, 25)
    )
    assert fitted["windows"] == plain["windows"] == [2]
    for key, ratio in (("mpjpe_mm", 0.75), ("local_mm", 0.9)):
        assert fitted[key][0] < ratio * plain[key][0], (key, plain, fitted)

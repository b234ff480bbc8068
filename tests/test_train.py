"""Stage-1 and stage-2 training on a tiny motion cache: run folders, checkpoints, resume, data.

The cache is built once per module from three clips cut from the shipped sample clip (CMU
skeleton): its first and last 60 % and the whole clip. They are all split "train" by the Bandai
split function; one copy of the cache marks 01_03 as "val" so that validation and
best-checkpoint selection run too.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from primocap.errors import PrimocapError
from primocap.model.checkpoint import load_prior, read_checkpoint, save_checkpoint
from primocap.model.config import Normalisation
from primocap.train.data import WindowSampler, mirror_permutation

SAMPLE = Path(__file__).resolve().parents[1] / "src" / "primocap" / "assets" / "samples" / "01_03.bvh"
CLIPS = ("01_01.bvh", "01_03.bvh", "Boxing_Toes.bvh")
REPO = Path(__file__).resolve().parents[1]


def _tiny_prior_cfg(cache, out, **kw):
    from primocap.train.prior import TrainPriorConfig

    base = dict(
        data=Path(cache),
        out=Path(out),
        preset="tiny",
        steps=2,
        batch_size=2,
        frames=16,
        vertex_frames=8,
        log_every=1,
        ckpt_every=1,
        val_every=1000,
        val_batches=1,
        warmup_steps=2,
        bf16=False,
        threads=1,
    )
    base.update(kw)
    return TrainPriorConfig(**base)


def _tiny_mapping_cfg(prior, cache, out, **kw):
    from primocap.train.mapping import TrainMappingConfig

    base = dict(
        prior=Path(prior),
        data=Path(cache),
        out=Path(out),
        steps=2,
        batch_size=2,
        max_frames=8,
        points_range=(16, 32),
        log_every=1,
        ckpt_every=1,
        val_every=1000,
        warmup_steps=2,
        bf16=False,
        threads=1,
    )
    base.update(kw)
    return TrainMappingConfig(**base)


def _steps(run: Path) -> list[int]:
    return [json.loads(l)["step"] for l in (run / "metrics.jsonl").read_text().splitlines() if l.strip()]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """Tiny cache, all clips in the train split (no validation split)."""
    from primocap.data.prepare import prepare_cache

    root = tmp_path_factory.mktemp("train-cache")
    return prepare_cache(_sample_clips(root), root / "cache", workers=1)


def _sample_clips(root: Path) -> list[Path]:
    """The clips named CLIPS, cut from the shipped sample: its first 60 %, all of it, its last 60 %."""
    head, motion = SAMPLE.read_text().split("MOTION\n", 1)
    lines = motion.strip().splitlines()  # "Frames: N", "Frame Time: dt", one row per frame
    rows = lines[2:]
    k = int(len(rows) * 0.6)
    out = []
    for name, part in zip(CLIPS, (rows[:k], rows, rows[-k:])):
        out.append(root / name)
        out[-1].write_text(head + f"MOTION\nFrames: {len(part)}\n{lines[1]}\n" + "\n".join(part) + "\n")
    return out


@pytest.fixture(scope="module")
def cache_val(cache, tmp_path_factory) -> Path:
    """The same cache with 01_03 in the validation split."""
    out = tmp_path_factory.mktemp("train-cache-val") / "cache"
    shutil.copytree(cache, out)
    meta = json.loads((out / "meta.json").read_text())
    for c in meta["clips"]:
        if c["name"] == "01_03.bvh":
            c["split"] = "val"
    (out / "meta.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def prior_run(cache_val, tmp_path_factory) -> Path:
    """A 2-step tiny prior run with validation."""
    from primocap.train.prior import train_prior

    out = tmp_path_factory.mktemp("prior-run") / "run"
    train_prior(_tiny_prior_cfg(cache_val, out))
    return out


@pytest.fixture(scope="module")
def body():
    from primocap.body.anny import AnnyBody

    return AnnyBody("decimated")


# -- the cache -------------------------------------------------------------------------------


def test_cache_layout(cache):
    from primocap.data.prepare import MotionCache

    c = MotionCache.load(cache)
    assert [x["name"] for x in c.clips] == list(CLIPS)
    assert all(x["split"] == "train" for x in c.clips)
    assert c.offsets[-1] == len(c.rot6d) == len(c.trans) == len(c.times)
    assert c.rot6d.shape[1:] == (len(c.meta["joint_names"]), 6)
    assert c.shapes.shape[0] == len(CLIPS)
    assert c.clip_indices("val") == []


# -- stage 1 ---------------------------------------------------------------------------------


def test_train_prior_smoke(prior_run):
    # the run flushed denormals while it ran, not after it (hypothesis' float strategies need them)
    assert float(torch.tensor([1e-39]) * 1.0) != 0.0
    for f in (
        "last.safetensors",
        "best.safetensors",
        "metrics.jsonl",
        "state.json",
        "loss.png",
        "ckpt/optim.pt",
        "ckpt/last.safetensors",
        "ckpt/state.json",
        "config.json",
    ):
        assert (prior_run / f).is_file(), f
    rows = [json.loads(l) for l in (prior_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    for k in ("total", "rec_pose", "rec_trans", "segment", "kl", "reg", "vertex", "lr"):
        assert all(np.isfinite(r[k]) for r in rows), k
    # validation runs at the last step (01_03 is "val")
    assert "val_mpjpe_mm" in rows[-1] and np.isfinite(rows[-1]["val_mpjpe_mm"])
    st = json.loads((prior_run / "state.json").read_text())
    assert st["step"] == 2 and st["best"] == pytest.approx(rows[-1]["val_mpjpe_mm"])
    assert (prior_run / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(prior_run.glob(".*.tmp")), "temporary files left behind"


def test_train_prior_without_val_split(cache, tmp_path):
    from primocap.train.prior import train_prior

    out = tmp_path / "run"
    train_prior(_tiny_prior_cfg(cache, out, vertex_frames=0))
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert "val_mpjpe_mm" not in rows[-1] and "vertex" not in rows[-1]
    assert (out / "best.safetensors").is_file() and (out / "last.safetensors").is_file()


def test_train_prior_window_range(cache_val, tmp_path, monkeypatch):
    """``window_s``: the training windows are drawn in that range, which the checkpoint stores;
    validation keeps Normalisation's range; a range that is not 0 < MIN <= MAX is refused."""
    import primocap.train.prior as P

    seen, real = {}, P.WindowSampler

    def spy(cache, split, modelled, norm, *a, **k):
        seen[split] = (norm.window_min_s, norm.window_max_s)
        return real(cache, split, modelled, norm, *a, **k)

    monkeypatch.setattr(P, "WindowSampler", spy)
    out = tmp_path / "run"
    P.train_prior(_tiny_prior_cfg(cache_val, out, vertex_frames=0, window_s=(1.0, 1.5)))
    d = Normalisation()
    assert seen == {"train": (1.0, 1.5), "val": (d.window_min_s, d.window_max_s)}
    _, meta = load_prior(out / "last.safetensors")
    assert (meta["normalisation"]["window_min_s"], meta["normalisation"]["window_max_s"]) == (1.0, 1.5)
    for bad in ((0.0, 2.0), (3.0, 2.0)):
        with pytest.raises(PrimocapError, match="--window-s"):
            P.train_prior(_tiny_prior_cfg(cache_val, tmp_path / "bad", window_s=bad))
    with pytest.raises(PrimocapError, match="normalisation"):  # resumed with another range
        P.train_prior(_tiny_prior_cfg(cache_val, out, vertex_frames=0, window_s=(1.0, 2.0), steps=3, resume=True))


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_augmentation_probabilities_outside_0_1_are_refused(prior_run, cache_val, tmp_path, value):
    from primocap.train.mapping import train_mapping
    from primocap.train.prior import train_prior

    with pytest.raises(PrimocapError, match=r"--tpose must lie in \[0, 1\]"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "prior", tpose=value))
    for name in ("tpose", "static_prob"):
        flag = name.replace("_", "-")
        with pytest.raises(PrimocapError, match=rf"--{flag} must lie in \[0, 1\]"):
            train_mapping(
                _tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, tmp_path / "map", **{name: value})
            )


def test_tpose_openings_reach_the_training_sampler(cache_val, tmp_path, monkeypatch):
    """``--tpose`` goes, with the body's T-pose, to the prior's training windows (not validation's)."""
    import primocap.train.prior as P

    seen, real = {}, P.WindowSampler

    def spy(cache, split, modelled, norm, *a, **k):
        s = real(cache, split, modelled, norm, *a, **k)
        seen[split] = s.tpose
        return s

    monkeypatch.setattr(P, "WindowSampler", spy)
    P.train_prior(_tiny_prior_cfg(cache_val, tmp_path / "run", vertex_frames=0, tpose=0.5))
    assert seen == {"train": 0.5, "val": 0.0}
    _, meta = load_prior(tmp_path / "run" / "last.safetensors")
    assert meta["extra"]["train"]["tpose"] == 0.5


def test_mapping_draws_the_motions_as_its_prior_was_trained_on(cache_val, tmp_path, monkeypatch):
    """``train mapping --prior-augmentations`` gives its training windows (not validation's) the
    motion augmentations recorded in the prior's checkpoint, mixing applied to every batch; off,
    the clips as they are; with ``--heading-plain`` the heading pass reads windows of its own,
    unaugmented; a prior that records no training options is refused."""
    import primocap.train.mapping as M
    import primocap.train.prior as P

    aug = dict(speed=(0.8, 1.25), bounce=(0.5, 2.0), jitter_deg=10.0, mix_upper=0.3, mix_limbs=0.5, reverse=0.2)
    P.train_prior(_tiny_prior_cfg(cache_val, tmp_path / "prior", vertex_frames=0, **aug))
    seen, real = [], M.WindowSampler

    def spy(cache, split, *a, **k):
        s = real(cache, split, *a, **k)
        s.mixed = 0
        mix = s.mix

        def counted(b, step):
            s.mixed += 1
            return mix(b, step)

        s.mix = counted
        seen.append((split, s))
        return s

    monkeypatch.setattr(M, "WindowSampler", spy)
    prior = tmp_path / "prior" / "last.safetensors"
    every = tuple(aug)
    M.train_mapping(_tiny_mapping_cfg(prior, cache_val, tmp_path / "on", prior_augmentations=every, steps=3))
    (_, train), (_, val) = seen
    got = {k: getattr(train, k) for k in ("speed", "bounce", "mix_upper", "mix_limbs", "reverse")}
    assert got == {k: v for k, v in aug.items() if k != "jitter_deg"}
    assert train.jitter == pytest.approx(np.deg2rad(10.0)) and train.mixed == 3
    assert (val.speed, val.mix_limbs, val.jitter) == ((1.0, 1.0), 0.0, 0.0)
    off = ((1.0, 1.0), (1.0, 1.0), 0.0, 0.0, 0.0, 0.0)
    for picked, want in (((), off), (("speed", "mix_limbs"), ((0.8, 1.25), (1.0, 1.0), 0.0, 0.5, 0.0, 0.0))):
        seen.clear()
        M.train_mapping(_tiny_mapping_cfg(prior, cache_val, tmp_path / "p", prior_augmentations=picked, force=True))
        train = seen[0][1]
        assert (train.speed, train.bounce, train.mix_upper, train.mix_limbs, train.reverse, train.jitter) == want
    # --heading-plain: the heading pass reads other windows, of the training clips as they are
    seen.clear()
    calls, losses = [], M.mapping_losses

    def spy_losses(enc, cfg, target, batch, pts, mask, centre, gen, decoding=None, seen=None):
        calls.append((batch, seen))
        return losses(enc, cfg, target, batch, pts, mask, centre, gen, decoding, seen)

    monkeypatch.setattr(M, "mapping_losses", spy_losses)
    M.train_mapping(
        _tiny_mapping_cfg(prior, cache_val, tmp_path / "hp", prior_augmentations=every, heading_plain=True, steps=3)
    )
    (s0, train), (s1, plain), (s2, _) = seen
    assert (s0, s1, s2) == ("train", "train", "val") and train.mixed == 3
    assert (plain.speed, plain.bounce, plain.mix_upper, plain.mix_limbs, plain.reverse, plain.jitter) == off
    assert len(calls) == 3 and all(h is not None and not torch.equal(h[0].heading, b.heading) for b, h in calls)
    with pytest.raises(PrimocapError, match="--heading-plain needs"):
        M.train_mapping(_tiny_mapping_cfg(prior, cache_val, tmp_path / "hp0", heading_plain=True))
    meta, tensors = read_checkpoint(prior)
    del meta["extra"]["train"]
    save_checkpoint(tmp_path / "bare.safetensors", tensors, meta)
    with pytest.raises(PrimocapError, match="records no training options"):
        M.train_mapping(
            _tiny_mapping_cfg(tmp_path / "bare.safetensors", cache_val, tmp_path / "x", prior_augmentations=True)
        )


def test_load_prior_strict(prior_run, body):
    model, meta = load_prior(prior_run / "last.safetensors", body)
    assert not model.training
    assert meta["kind"] == "motion-prior" and meta["step"] == 2
    assert meta["body_model"] == body.body_id
    assert meta["modelled_joints"] == [body.joint_names[i] for i in body.modelled_indices]
    assert meta["config"]["num_joints"] == len(body.modelled_indices) == 21
    assert meta["config"]["latent_dim"] == 8  # tiny
    assert Normalisation(**meta["normalisation"]).frames == 16
    _, state = read_checkpoint(prior_run / "last.safetensors")
    ref = model.state_dict()
    assert set(state) == set(ref)
    for k in ref:
        torch.testing.assert_close(state[k], ref[k])
    best, _ = load_prior(prior_run / "best.safetensors", body)


def test_corrupt_checkpoints_refused(prior_run, tmp_path, body):
    data = (prior_run / "last.safetensors").read_bytes()
    cut = tmp_path / "truncated.safetensors"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(PrimocapError):
        load_prior(cut, body)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint at all" * 10)
    with pytest.raises(PrimocapError):
        load_prior(junk)
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    with pytest.raises(PrimocapError):
        load_prior(empty)
    with pytest.raises(PrimocapError):
        load_prior(tmp_path / "missing.safetensors")


def test_checkpoint_without_metadata_refused(tmp_path):
    from safetensors.torch import save_file

    p = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(p))
    with pytest.raises(PrimocapError, match="metadata"):
        read_checkpoint(p)


@pytest.mark.parametrize(
    "raw",
    [
        "{not json",
        json.dumps({"kind": "motion-prior", "config": {"foo": 1}}),
        json.dumps({"kind": "motion-prior", "config": {}}),
    ],
    ids=["json", "config", "keys"],
)
def test_malformed_metadata_refused(tmp_path, raw, body):
    from safetensors.torch import save_file

    p = tmp_path / "bad.safetensors"
    save_file({"w": torch.zeros(2)}, str(p), metadata={"primocap": raw})
    with pytest.raises(PrimocapError):
        load_prior(p, body)


def test_checkpoint_for_other_body_refused(prior_run, tmp_path, body):
    model, meta = load_prior(prior_run / "last.safetensors")
    other = dict(meta, body_model="smplh")
    save_checkpoint(tmp_path / "other.safetensors", model, other)
    with pytest.raises(PrimocapError, match="body model"):
        load_prior(tmp_path / "other.safetensors", body)
    load_prior(tmp_path / "other.safetensors")  # without a body: no check
    joints = dict(meta, modelled_joints=meta["modelled_joints"][:-1])
    save_checkpoint(tmp_path / "joints.safetensors", model, joints)
    with pytest.raises(PrimocapError, match="joint set"):
        load_prior(tmp_path / "joints.safetensors", body)


def test_checkpoint_config_mismatch_refused(prior_run, tmp_path):
    model, meta = load_prior(prior_run / "last.safetensors")
    bad = dict(meta, config=dict(meta["config"], latent_dim=16))
    save_checkpoint(tmp_path / "bad.safetensors", model, bad)
    with pytest.raises(PrimocapError, match="do not match"):
        load_prior(tmp_path / "bad.safetensors")
    wrong_kind = dict(meta, kind="pointcloud-encoder")
    save_checkpoint(tmp_path / "kind.safetensors", model, wrong_kind)
    with pytest.raises(PrimocapError, match="not a motion prior"):
        load_prior(tmp_path / "kind.safetensors")


def test_existing_run_folder_refused(prior_run, cache_val):
    from primocap.train.prior import train_prior

    with pytest.raises(PrimocapError, match="--resume"):
        train_prior(_tiny_prior_cfg(cache_val, prior_run))


def test_bad_train_arguments(cache, tmp_path):
    from primocap.train.prior import train_prior

    with pytest.raises(PrimocapError):
        train_prior(_tiny_prior_cfg(cache, tmp_path / "a", steps=0))
    with pytest.raises(PrimocapError):
        train_prior(_tiny_prior_cfg(cache, tmp_path / "b", frames=1))
    with pytest.raises(PrimocapError):
        train_prior(_tiny_prior_cfg(tmp_path / "no-cache", tmp_path / "c"))
    for bad, match in (
        ({"still": 1.5}, "--still"),
        ({"mix_upper": -0.1}, "--mix-upper"),
        ({"mix_limbs": 1.5}, "--mix-limbs"),
        ({"jitter_deg": 120.0}, "--jitter-deg"),
        ({"window_s": (3.0, 1.0)}, "--window-s"),
    ):
        with pytest.raises(PrimocapError, match=match):
            train_prior(_tiny_prior_cfg(cache, tmp_path / "d", **bad))


def test_resume_continues(cache, tmp_path):
    from primocap.train.prior import train_prior

    out = tmp_path / "run"
    train_prior(_tiny_prior_cfg(cache, out, steps=4, ckpt_every=2, vertex_frames=0))
    assert json.loads((out / "state.json").read_text())["step"] == 4
    train_prior(_tiny_prior_cfg(cache, out, steps=6, ckpt_every=2, vertex_frames=0, resume=True))
    assert _steps(out) == [1, 2, 3, 4, 5, 6]
    assert json.loads((out / "state.json").read_text())["step"] == 6
    meta, _ = read_checkpoint(out / "last.safetensors")
    assert meta["step"] == 6
    # resuming a finished run does nothing and keeps the log
    train_prior(_tiny_prior_cfg(cache, out, steps=6, ckpt_every=2, vertex_frames=0, resume=True))
    assert _steps(out) == [1, 2, 3, 4, 5, 6]


class _Killed(BaseException):
    pass


def _killed_at(monkeypatch, kill_step: int, run) -> None:
    """``run()`` with the training sampler killed when asked for the batch of ``kill_step``."""
    real = WindowSampler.batch

    def batch(self, step, batch_size):
        if step == kill_step:
            raise _Killed()
        return real(self, step, batch_size)

    monkeypatch.setattr(WindowSampler, "batch", batch)
    with pytest.raises(_Killed):
        run()
    monkeypatch.setattr(WindowSampler, "batch", real)


def test_resume_after_interruption_drops_unsaved_steps(cache, tmp_path, monkeypatch):
    """Interrupted after step 3 (last checkpoint at 2): the resumed log has no gap or duplicate."""
    from primocap.train import prior as tp

    out = tmp_path / "run"
    # steps 1..3 are done and logged, the checkpoint is at step 2
    _killed_at(
        monkeypatch, 3, lambda: tp.train_prior(_tiny_prior_cfg(cache, out, steps=6, ckpt_every=2, vertex_frames=0))
    )
    assert _steps(out) == [1, 2, 3]
    assert json.loads((out / "state.json").read_text())["step"] == 2
    tp.train_prior(_tiny_prior_cfg(cache, out, steps=6, ckpt_every=2, vertex_frames=0, resume=True))
    assert _steps(out) == [1, 2, 3, 4, 5, 6]
    assert json.loads((out / "state.json").read_text())["step"] == 6


def test_resume_is_exact(cache, tmp_path, monkeypatch):
    """The module doc promises that --resume continues exactly: an interrupted and resumed run
    logs the same losses as an uninterrupted one."""
    from primocap.train import prior as tp

    kw = dict(steps=6, ckpt_every=2, vertex_frames=0)
    tp.train_prior(_tiny_prior_cfg(cache, tmp_path / "ref", **kw))
    _killed_at(monkeypatch, 4, lambda: tp.train_prior(_tiny_prior_cfg(cache, tmp_path / "run", **kw)))
    tp.train_prior(_tiny_prior_cfg(cache, tmp_path / "run", resume=True, **kw))

    def totals(run):
        return [json.loads(l)["total"] for l in (run / "metrics.jsonl").read_text().splitlines()]

    assert totals(tmp_path / "run") == pytest.approx(totals(tmp_path / "ref"), rel=1e-6)


def test_weight_average_is_the_exponential_mean_and_gives_the_weights_back():
    from primocap.train.runstate import WeightAverage

    torch.manual_seed(0)
    net = torch.nn.BatchNorm1d(3)  # float weights and buffers, and an integer buffer
    w0 = net.weight.detach().clone()
    avg = WeightAverage(net, 0.75)
    steps = [torch.randn(3) for _ in range(3)]
    for w in steps:
        with torch.no_grad():
            net.weight.copy_(w)
        avg.update(net)
    naive = w0
    for w in steps:
        naive = 0.75 * naive + 0.25 * w
    assert "num_batches_tracked" not in avg.values
    with avg.applied(net):
        assert torch.allclose(net.weight, naive)
    assert torch.equal(net.weight.detach(), steps[-1])  # the step's weights are back
    for bad in (0.0, 1.0, -0.5):
        with pytest.raises(PrimocapError, match="--ema"):
            WeightAverage(net, bad)


def test_ema_run_keeps_the_average_and_resumes_it_exactly(cache_val, tmp_path, monkeypatch):
    """With --ema, best.safetensors holds the average the validation scored (not the step's
    weights), and a run interrupted and resumed ends with the same average as one that was not."""
    from primocap.train import prior as tp

    kw = dict(steps=4, ckpt_every=2, vertex_frames=0, val_every=4, ema=0.5)
    tp.train_prior(_tiny_prior_cfg(cache_val, tmp_path / "ref", **kw))
    _, best = read_checkpoint(tmp_path / "ref" / "best.safetensors")
    _, last = read_checkpoint(tmp_path / "ref" / "last.safetensors")
    _, avg = read_checkpoint(tmp_path / "ref" / "ckpt" / "average.safetensors")
    assert all(torch.equal(best[k], avg[k]) for k in best)
    assert not all(torch.equal(best[k], last[k]) for k in best)
    rows = [json.loads(l) for l in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["val_mpjpe_mm"] != rows[-1]["step_val_mpjpe_mm"]  # the average and the step scored
    _killed_at(monkeypatch, 3, lambda: tp.train_prior(_tiny_prior_cfg(cache_val, tmp_path / "run", **kw)))
    tp.train_prior(_tiny_prior_cfg(cache_val, tmp_path / "run", resume=True, **kw))
    _, resumed = read_checkpoint(tmp_path / "run" / "best.safetensors")
    assert all(torch.allclose(resumed[k], best[k], rtol=1e-5, atol=1e-7) for k in best)


def test_resume_with_other_preset_refused(cache, tmp_path):
    from primocap.train.prior import train_prior

    out = tmp_path / "run"
    train_prior(_tiny_prior_cfg(cache, out, steps=1, vertex_frames=0))
    with pytest.raises(PrimocapError, match="preset"):
        train_prior(_tiny_prior_cfg(cache, out, steps=2, vertex_frames=0, preset="ablation-m4", resume=True))
    # nor with another normalisation (a run begun on absolute heights stays on them)
    with pytest.raises(PrimocapError, match="normalisation"):
        train_prior(_tiny_prior_cfg(cache, out, steps=2, vertex_frames=0, height_ref=None, resume=True))
    train_prior(_tiny_prior_cfg(cache, out, steps=2, vertex_frames=0, resume=True))
    assert _steps(out) == [1, 2]


def test_force_starts_afresh(cache, tmp_path):
    from primocap.train.prior import train_prior

    out = tmp_path / "run"
    train_prior(_tiny_prior_cfg(cache, out, steps=2, vertex_frames=0))
    train_prior(_tiny_prior_cfg(cache, out, steps=1, vertex_frames=0, force=True))
    assert _steps(out) == [1]
    assert json.loads((out / "state.json").read_text())["step"] == 1


@pytest.mark.slow
def test_sigkill_and_resume_cli(cache, tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    base = [
        sys.executable,
        "-m",
        "primocap.cli",
        "train",
        "prior",
        "--data",
        str(cache),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--batch-size",
        "2",
        "--frames",
        "16",
        "--vertex-frames",
        "0",
        "--ckpt-every",
        "5",
        "--log-every",
        "5",
        "--val-every",
        "1000000",
        "--no-bf16",
        "--threads",
        "1",
    ]
    log = open(tmp_path / "first.log", "wb")
    proc = subprocess.Popen(base + ["--steps", "400"], env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    state = out / "state.json"
    killed_at = None
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            try:
                st = json.loads(state.read_text())
            except (OSError, ValueError):
                st = None
            if st is not None and st["step"] >= 10:
                proc.send_signal(signal.SIGKILL)
                killed_at = st["step"]
                break
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        log.close()
    assert killed_at is not None, (tmp_path / "first.log").read_text()[-2000:]
    assert proc.returncode == -signal.SIGKILL
    target = max(30, (killed_at // 5 + 3) * 5)  # normally 30; later if the poll was slow
    print(f"killed at step {killed_at}, resuming to {target}")
    res = subprocess.run(
        base + ["--resume", "--steps", str(target)], env=env, cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming" in res.stdout
    steps = _steps(out)
    assert steps == list(range(5, target + 1, 5)), steps
    assert json.loads(state.read_text())["step"] == target
    meta, _ = read_checkpoint(out / "last.safetensors")
    assert meta["step"] == target


# -- stage 2 ---------------------------------------------------------------------------------


def test_train_mapping_smoke(prior_run, cache_val, tmp_path, body):
    from primocap.train.mapping import load_encoder, train_mapping

    out = tmp_path / "map"
    train_mapping(_tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, out))
    for f in ("last.safetensors", "best.safetensors", "metrics.jsonl", "state.json", "ckpt/optim.pt"):
        assert (out / f).is_file(), f
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert all(np.isfinite(r["total"]) and r["total"] >= 0 for r in rows)
    assert "val_kl" in rows[-1]
    enc, meta = load_encoder(out / "last.safetensors", body)
    assert not enc.training and meta["kind"] == "pointcloud-encoder"
    prior, _ = load_prior(prior_run / "last.safetensors")
    assert enc.cfg == prior.cfg
    # the two kinds of checkpoint are not interchangeable
    with pytest.raises(PrimocapError):
        load_prior(out / "last.safetensors")
    with pytest.raises(PrimocapError):
        load_encoder(prior_run / "last.safetensors")
    # resume to step 3
    train_mapping(_tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, out, steps=3, resume=True))
    assert _steps(out) == [1, 2, 3]


def test_train_mapping_with_ema_keeps_the_average(prior_run, cache_val, tmp_path):
    from primocap.train.mapping import train_mapping

    out = tmp_path / "map"
    train_mapping(_tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, out, ema=0.5))
    _, best = read_checkpoint(out / "best.safetensors")
    _, last = read_checkpoint(out / "last.safetensors")
    _, avg = read_checkpoint(out / "ckpt" / "average.safetensors")
    assert all(torch.equal(best[k], avg[k]) for k in best)
    assert not all(torch.equal(best[k], last[k]) for k in best)
    train_mapping(_tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, out, steps=3, ema=0.5, resume=True))
    assert _steps(out) == [1, 2, 3]


def test_train_mapping_windows_the_prior_s_and_validates_on_3_to_5_s(prior_run, cache_val, tmp_path, monkeypatch):
    """Training windows come from the prior's normalisation (or --window-s), validation windows
    from Normalisation's 3-5 s whatever the prior was trained on, so that legs compare."""
    from primocap.train import mapping as tm

    meta, weights = read_checkpoint(prior_run / "last.safetensors")
    meta["normalisation"] = dict(meta["normalisation"], window_min_s=1.0, window_max_s=1.5)
    from safetensors.torch import save_file

    save_file(weights, str(tmp_path / "prior.safetensors"), metadata={"primocap": json.dumps(meta)})
    seen = []
    real = tm.make_batch

    def spy(sampler, body, faces, norm, modelled, cfg, step):
        seen.append((step >= 10_000_000, norm.window_min_s, norm.window_max_s))
        return real(sampler, body, faces, norm, modelled, cfg, step)

    monkeypatch.setattr(tm, "make_batch", spy)
    tm.train_mapping(_tiny_mapping_cfg(tmp_path / "prior.safetensors", cache_val, tmp_path / "a", max_frames=64))
    assert {(s[1], s[2]) for s in seen if not s[0]} == {(1.0, 1.5)}
    assert {(s[1], s[2]) for s in seen if s[0]} == {(3.0, 5.0)}
    seen.clear()
    cfg = _tiny_mapping_cfg(tmp_path / "prior.safetensors", cache_val, tmp_path / "b", window_s=(2.0, 2.5))
    tm.train_mapping(cfg)
    assert {(s[1], s[2]) for s in seen if not s[0]} == {(2.0, 2.5)}
    with pytest.raises(PrimocapError, match="--window-s"):
        tm.train_mapping(
            _tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, tmp_path / "c", window_s=(3.0, 1.0))
        )


def test_train_mapping_joint_term_enters_the_loss(prior_run, cache_val, tmp_path):
    """``joints_weight``: the decoded codes' joint error is logged and weighted into the total
    beside eq. 5's KL and the heading and centre terms; off by default."""
    from primocap.train.mapping import train_mapping

    for w in (0.0, 50.0):
        out = tmp_path / f"map{w}"
        cfg = _tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, out, joints_weight=w)
        train_mapping(cfg)
        rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
        for r in rows:
            rest = r["kl"] + cfg.heading_weight * r["heading"] + cfg.centre_weight * r["centre"]
            if w:
                assert r["joints"] > 0
                assert r["total"] == pytest.approx(rest + w * r["joints"], rel=1e-5)
            else:
                assert "joints" not in r and r["total"] == pytest.approx(rest, rel=1e-5)


def test_train_mapping_joint_term_in_float32_under_bf16(prior_run, cache_val, tmp_path, monkeypatch):
    """With bf16 autocast, the joint term still gets a float32 decoded motion and runs its
    forward kinematics with autocast off (bf16 kinematics are millimetres off)."""
    import primocap.train.mapping as M

    seen, real = [], M.joint_loss

    def spy(body, dec, batch, norm):
        seen.append((dec.pose6d.dtype, dec.trans.dtype, torch.is_autocast_enabled("cpu")))
        return real(body, dec, batch, norm)

    monkeypatch.setattr(M, "joint_loss", spy)
    cfg = _tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, tmp_path / "m", joints_weight=50.0, bf16=True)
    M.train_mapping(cfg)
    assert seen and all(s == (torch.float32, torch.float32, False) for s in seen)


def test_mapping_heading_pass_reads_the_windows_it_is_given(prior_run, cache_val, body):
    """``mapping_losses(..., seen=(batch, clouds, mask))``: the heading term is that of those
    windows, as if they were the batch; the KL and centre terms stay the batch's."""
    from primocap.data.prepare import MotionCache
    from primocap.model.pointnet import PointCloudEncoder, PointEncoderConfig
    from primocap.train.mapping import make_batch, mapping_losses

    prior, pmeta = load_prior(prior_run / "last.safetensors", body)
    norm = Normalisation(**pmeta["normalisation"])
    cfg = _tiny_mapping_cfg("unused", cache_val, "unused")
    sampler = WindowSampler(MotionCache.load(cache_val), "train", body.modelled_indices, norm, seed=0)
    enc = PointCloudEncoder(prior.cfg, PointEncoderConfig(heading=True)).eval()

    def terms(step, seen=None):
        b, pts, mask, centre = make_batch(sampler, body, body.faces(), norm, body.modelled_indices, cfg, step)
        with torch.no_grad():
            target = prior.encoder(b.pose6d, b.trans, b.t)
            gen = torch.Generator().manual_seed(3)
            return (b, pts, mask), mapping_losses(enc, cfg, target, b, pts, mask, centre, gen, seen=seen)

    first, own = terms(0)
    other, theirs = terms(1)
    _, mixed = terms(0, seen=other)
    assert not torch.equal(first[0].heading, other[0].heading)
    torch.testing.assert_close(mixed["heading"], theirs["heading"])
    for k in ("kl", "centre"):
        torch.testing.assert_close(mixed[k], own[k])
    assert not torch.allclose(mixed["heading"], own["heading"])


def test_train_mapping_bad_balance(prior_run, cache_val, tmp_path):
    from primocap.train.mapping import train_mapping

    with pytest.raises(PrimocapError, match="--balance"):
        train_mapping(_tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, tmp_path / "m", balance=1.5))
    with pytest.raises(PrimocapError, match="--joints-weight"):
        train_mapping(_tiny_mapping_cfg(prior_run / "last.safetensors", cache_val, tmp_path / "m", joints_weight=-1))


def test_train_mapping_refuses_other_body_prior(prior_run, cache, tmp_path):
    from primocap.train.mapping import train_mapping

    model, meta = load_prior(prior_run / "last.safetensors")
    save_checkpoint(tmp_path / "other.safetensors", model, dict(meta, body_model="smpl"))
    with pytest.raises(PrimocapError, match="body model"):
        train_mapping(_tiny_mapping_cfg(tmp_path / "other.safetensors", cache, tmp_path / "map"))


def test_reversed_windows_play_the_same_poses_backwards(cache, body):
    """``reverse`` 1: each window shows the frames of the forward window (the same seed, so the
    same clip, stretch and frames) last first, at mirrored times: its joint rotations (the root
    aside, which the window's random turn changes) are the forward ones in reverse order, its time
    gaps the forward ones reversed, its times still increasing in [0, 1]."""
    from primocap.data.prepare import MotionCache

    c = MotionCache.load(cache)
    norm = Normalisation(frames=16)
    fwd, back = (
        WindowSampler(c, "train", body.modelled_indices, norm, seed=0, mirror=False, reverse=r) for r in (0.0, 1.0)
    )
    f = fwd.window(np.random.default_rng(3))
    b = back.window(np.random.default_rng(3))
    torch.testing.assert_close(b[0][:, 1:], f[0].flip(0)[:, 1:])
    torch.testing.assert_close(b[2].diff(), f[2].diff().flip(0))
    assert bool((b[2].diff() >= 0).all()) and 0 <= float(b[2][0]) and float(b[2][-1]) <= 1 + 1e-6
    assert not torch.allclose(b[0][:, 1:], f[0][:, 1:])


def test_tpose_windows_open_with_the_arms_out_then_turn_into_the_motion(cache, body):
    """``tpose`` 1: each window holds one frame with its arm joints in the body's T-pose until its
    transition, then goes on with the motion of the window drawn without the option (the same
    clip, stretch and frames), its arms turning into the motion's."""
    from primocap.data.prepare import MotionCache
    from primocap.geometry.rotations import sixd_to_rotmat

    c = MotionCache.load(cache)
    norm = Normalisation(frames=32)
    mod = body.modelled_indices
    T = body.t_pose()[mod]
    arms = [
        i
        for i, j in enumerate(mod)
        if body.semantic.get(body.joint_names[j], "")[2:] in ("upperarm", "forearm", "hand")
    ]
    rest = [i for i in range(1, len(mod)) if i not in arms]
    plain = WindowSampler(c, "train", mod, norm, seed=0, mirror=False)
    opened = WindowSampler(c, "train", mod, norm, seed=0, mirror=False, tpose=1.0, tpose_rotations=body.t_pose())
    assert sorted(opened.tpose_mod.tolist()) == sorted(arms)  # the joints the T-pose moves: both arms
    seen_tpose = seen_motion = 0
    for k in range(12):
        f, o = plain.window(np.random.default_rng(k)), opened.window(np.random.default_rng(k))
        Rf, Ro = sixd_to_rotmat(f[0][:, arms]), sixd_to_rotmat(o[0][:, arms])
        at_tpose = (Ro - T[arms]).abs().flatten(1).amax(1) < 1e-4  # (n,) frames in the T-pose
        at_motion = (Ro - Rf).abs().flatten(1).amax(1) < 1e-4
        assert bool((at_tpose | at_motion).any())
        # in the T-pose first, the motion last: no frame goes back
        first_motion = int(at_motion.float().argmax()) if bool(at_motion.any()) else len(at_motion)
        assert not bool(at_tpose[first_motion:].any())
        held = int((~at_tpose).float().argmax()) if not bool(at_tpose.all()) else len(at_tpose)
        if 0 < held < len(at_tpose):  # the T-pose held still, then the other joints go on with the motion
            torch.testing.assert_close(o[0][:held, rest], o[0][held - 1 : held, rest].expand(held, -1, -1))
            torch.testing.assert_close(o[0][held:, rest], f[0][held:, rest])
        seen_tpose += int(at_tpose[0])
        seen_motion += int(at_motion[-1])
    assert seen_tpose >= 6 and seen_motion >= 3  # windows that open in the T-pose, that end in the motion
    with pytest.raises(PrimocapError, match="tpose needs"):
        WindowSampler(c, "train", mod, norm, tpose=0.5)


def test_sample_clouds_shapes(cache, body):
    from primocap.data.prepare import MotionCache
    from primocap.train.mapping import make_batch

    c = MotionCache.load(cache)
    norm = Normalisation(frames=16)
    sampler = WindowSampler(c, "train", body.modelled_indices, norm, seed=0)
    cfg = _tiny_mapping_cfg("unused", cache, "unused", partial_prob=1.0)
    batch, pts, mask, _ = make_batch(sampler, body, body.faces(), norm, body.modelled_indices, cfg, 0)
    B, n = batch.t.shape
    assert B == 2 and n == 8  # clip(round(fps * duration), 8, max_frames=8)
    assert pts.shape[:2] == (B, n) and pts.shape[-1] == 3 and mask.shape == pts.shape[:-1]
    assert 16 <= pts.shape[2] <= 32
    assert mask.any(-1).all()  # partial clouds still see something in every frame
    assert torch.isfinite(pts).all()
    # normalised: centred horizontally, within a few body sizes
    assert pts[mask].abs().max() < 3.0
    b2, p2, m2, _ = make_batch(sampler, body, body.faces(), norm, body.modelled_indices, cfg, 0)
    torch.testing.assert_close(p2, pts)


def test_sample_clouds_at_world_height(cache, body):
    """With a prior's height_ref, clouds are sampled at the motion's world height (as capture
    sees them) and the centre returned carries the window's vertical move: the same points and
    centre, in world terms, as with absolute heights."""
    from dataclasses import replace

    from primocap.data.prepare import MotionCache
    from primocap.train.mapping import sample_clouds

    c = MotionCache.load(cache)
    norm = Normalisation(frames=16, canonical_heading=True, height_ref=0.5)
    sampler = WindowSampler(c, "train", body.modelled_indices, norm, seed=0)
    from primocap.train.data import Batch

    rng = np.random.default_rng(3)
    batch = Batch(*(torch.stack(x) for x in zip(*[sampler.window(rng) for _ in range(2)])))
    assert (batch.center[:, 2].abs() > 0.05).all()  # the sample clip's root is well above 0.5 m
    s = norm.trans_scale
    absolute = replace(batch, trans=batch.trans + batch.center[:, None] * torch.tensor([0, 0, 1 / s]))
    absolute = replace(absolute, center=batch.center * torch.tensor([1.0, 1.0, 0.0]))
    outs = []
    for nm, b in ((norm, batch), (replace(norm, height_ref=None), absolute)):
        gen = torch.Generator().manual_seed(4)
        pts, mask, centre = sample_clouds(body, body.faces(), b, nm, body.modelled_indices, 32, 0.0, False, gen)
        outs.append((pts, centre, b.center))
    (p1, c1, C1), (p2, c2, C2) = outs
    torch.testing.assert_close(p1, p2, atol=1e-5, rtol=0)  # the same clouds about the same horizontal centre
    # the root's mean position in world coordinates: the prior's centre + the encoder's target
    torch.testing.assert_close(C1[:, 2] / s, -c1[:, 2], atol=1e-6, rtol=0)
    assert torch.allclose(c2[:, 2], torch.zeros(2))
    torch.testing.assert_close(c1[:, :2], c2[:, :2])


def test_init_encoder_adds_the_height_output(tmp_path, body):
    """An encoder without the height output warm-starts one with it: the same codes and frame
    outputs, the height output 0; the same architecture loads exactly, also into a prior with a
    wider decoder."""
    from dataclasses import asdict, replace

    from primocap.model.checkpoint import prior_meta
    from primocap.model.config import preset
    from primocap.model.pointnet import PointCloudEncoder, PointEncoderConfig
    from primocap.train.mapping import init_encoder

    cfg = preset("tiny", num_joints=len(body.modelled_indices), shape_dim=body.shape_dim)
    torch.manual_seed(0)
    old = PointCloudEncoder(cfg, PointEncoderConfig(heading=True)).eval()
    meta = prior_meta(cfg, Normalisation(canonical_heading=True), body, "test", 0)
    pc = asdict(old.pcfg)
    pc.pop("height")  # as encoders saved before the option
    save_checkpoint(tmp_path / "old.safetensors", old, dict(meta, kind="pointcloud-encoder", pointnet=pc))
    new = PointCloudEncoder(cfg, PointEncoderConfig(heading=True, height=True)).eval()
    init_encoder(new, tmp_path / "old.safetensors", body)
    g = torch.Generator().manual_seed(1)
    pts, mask, t = torch.randn(2, 5, 20, 3, generator=g), torch.ones(2, 5, 20, dtype=torch.bool), torch.rand(2, 5)
    with torch.no_grad():
        mu0, lv0, out0 = old.read(pts, mask, t)
        mu1, lv1, out1 = new.read(pts, mask, t)
    torch.testing.assert_close(mu1, mu0)
    torch.testing.assert_close(out1[:, :6], out0)
    fresh = PointCloudEncoder(cfg, PointEncoderConfig(heading=True, height=True))
    assert torch.equal(fresh.read(pts, mask, t)[2][:, 6], torch.zeros(2))  # untrained: the reference height
    assert out1.shape == (2, 7) and torch.equal(out1[:, 6], torch.zeros(2))
    with torch.no_grad():  # the height output is the centre's third entry of both readings
        new.frame_head.bias[6] = 0.25
        h, _, _, c = new.hypotheses(pts, mask, t, gen=torch.Generator().manual_seed(0))
        _, _, _, c0 = old.hypotheses(pts, mask, t, gen=torch.Generator().manual_seed(0))
    torch.testing.assert_close(c[..., 2], torch.full((2, 2), 0.25))
    assert torch.equal(c0[..., 2], torch.zeros(2, 2))
    torch.testing.assert_close(c[..., :2], c0[..., :2])
    same = PointCloudEncoder(cfg, PointEncoderConfig(heading=True)).eval()
    init_encoder(same, tmp_path / "old.safetensors", body)
    for k, v in old.state_dict().items():
        torch.testing.assert_close(same.state_dict()[k], v)
    with pytest.raises(PrimocapError, match="architecture"):
        init_encoder(PointCloudEncoder(cfg, PointEncoderConfig(heading=False)), tmp_path / "old.safetensors", body)
    # into a prior grown from the encoder's (`train prior --primitive-hidden`): the decoder's width is not the encoder's
    grown = PointCloudEncoder(replace(cfg, primitive_hidden=2 * cfg.primitive_hidden), PointEncoderConfig(heading=True))
    init_encoder(grown, tmp_path / "old.safetensors", body)
    for k, v in old.state_dict().items():
        torch.testing.assert_close(grown.state_dict()[k], v)
    with pytest.raises(PrimocapError, match="another model config"):
        init_encoder(
            PointCloudEncoder(replace(cfg, d_model=2 * cfg.d_model), PointEncoderConfig(heading=True)),
            tmp_path / "old.safetensors",
            body,
        )


# -- data ------------------------------------------------------------------------------------


def test_mirror_permutation(body):
    names = body.joint_names
    perm = mirror_permutation(names)
    assert len(perm) == len(names)
    idx = names.index
    assert perm[idx("LeftArm")] == idx("RightArm") and perm[idx("RightArm")] == idx("LeftArm")
    assert perm[idx("LHipJoint")] == idx("RHipJoint") and perm[idx("RHipJoint")] == idx("LHipJoint")
    assert perm[idx("LThumb")] == idx("RThumb")
    assert perm[idx("LeftHandFinger1")] == idx("RightHandFinger1")
    for central in ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head"):
        assert perm[idx(central)] == idx(central)
    # an involution
    assert [perm[p] for p in perm] == list(range(len(names)))
    # every twin is found (no left joint maps to itself)
    for n, p in zip(names, perm):
        if n.startswith(("Left", "Right", "LHip", "RHip", "LThumb", "RThumb")):
            assert names[p] != n


def test_mirror_permutation_unknown_names():
    assert mirror_permutation(["Hips", "LeftFoo", "Other"]) == [0, 1, 2]


def test_window_sampler_deterministic(cache, body):
    from primocap.data.prepare import MotionCache

    c = MotionCache.load(cache)
    norm = Normalisation(frames=16)
    s1 = WindowSampler(c, "train", body.modelled_indices, norm, seed=3)
    s2 = WindowSampler(c, "train", body.modelled_indices, norm, seed=3)
    a, b = s1.batch(7, 4), s2.batch(7, 4)
    for f in ("pose6d", "trans", "t", "beta", "center", "duration"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f))
    # order independent: step 7 after step 2 is the same batch
    s2.batch(2, 4)
    torch.testing.assert_close(s2.batch(7, 4).pose6d, a.pose6d)
    assert not torch.allclose(s1.batch(8, 4).pose6d, a.pose6d)
    s3 = WindowSampler(c, "train", body.modelled_indices, norm, seed=4)
    assert not torch.allclose(s3.batch(7, 4).pose6d, a.pose6d)
    # shapes and ranges
    J = len(body.modelled_indices)
    assert a.pose6d.shape == (4, 16, J, 6) and a.trans.shape == (4, 16, 3) and a.t.shape == (4, 16)
    assert a.beta.shape == (4, body.shape_dim)
    assert (a.t >= 0).all() and (a.t <= 1 + 1e-5).all()
    assert (a.t[:, 1:] >= a.t[:, :-1]).all()
    assert ((a.duration >= norm.window_min_s - 1e-5) & (a.duration <= norm.window_max_s + 1e-5)).all()
    # horizontally centred (mean of the window's root positions)
    torch.testing.assert_close(a.trans[..., :2].mean(1), torch.zeros(4, 2), atol=0.05, rtol=0)


def test_window_sampler_mirror_is_a_valid_pose(cache, body):
    """Mirrored windows are rotations with left and right joints swapped."""
    from primocap.data.prepare import MotionCache
    from primocap.geometry.rotations import sixd_to_rotmat

    c = MotionCache.load(cache)
    norm = Normalisation(frames=8)
    s = WindowSampler(c, "train", body.modelled_indices, norm, mirror=True, seed=0)
    names = [body.joint_names[i] for i in body.modelled_indices]
    mm = s.mirror_mod.tolist()
    assert names[mm[names.index("LeftArm")]] == "RightArm"
    assert names[mm[names.index("Hips")]] == "Hips"
    b = s.batch(0, 6)
    R = sixd_to_rotmat(b.pose6d)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=2e-3, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2]), atol=2e-3, rtol=0)


def test_window_sampler_empty_split(cache, body):
    from primocap.data.prepare import MotionCache

    with pytest.raises(PrimocapError, match="no clips"):
        WindowSampler(MotionCache.load(cache), "test", body.modelled_indices, Normalisation())


def test_widen_mlp_keeps_the_function_and_trains_the_new_units():
    """Growing an MLP's hidden widths: the same outputs (naive reference: the narrow MLP), the old
    block kept, zero columns into kept units, and gradients on those columns at once."""
    from primocap.model.checkpoint import widen_mlp
    from primocap.model.layers import mlp

    torch.manual_seed(0)
    narrow, wide = mlp([5, 8, 8, 3], 0.1), mlp([5, 16, 16, 3], 0.1)
    narrow[-1].weight.data.normal_()  # a non-trivial output layer
    state = {f"net.{k}": v for k, v in narrow.state_dict().items()}
    holder = torch.nn.Module()
    holder.net = wide
    grown = widen_mlp(state, holder, "net.")
    holder.load_state_dict(grown)
    x = torch.randn(7, 5, dtype=torch.float64)
    torch.testing.assert_close(wide.double()(x), narrow.double()(x))
    torch.testing.assert_close(wide[2].weight[:8, :8], narrow[2].weight)
    assert (wide[2].weight[:8, 8:] == 0).all() and (wide[4].weight[:, 8:] == 0).all()
    wide(x).pow(2).sum().backward()
    assert wide[4].weight.grad[:, 8:].abs().sum() > 0 and wide[2].weight.grad[:8, 8:].abs().sum() > 0
    with pytest.raises(PrimocapError, match="cannot grow net.0.weight"):
        widen_mlp({f"net.{k}": v for k, v in mlp([5, 32, 32, 3]).state_dict().items()}, holder, "net.")


def test_init_grows_the_primitive_mlp_of_a_narrower_prior(prior_run, cache_val, tmp_path, body):
    """train prior --init with a wider --primitive-hidden decodes as the checkpoint at step 0;
    a narrower one is refused."""
    from primocap.train.prior import train_prior

    src = prior_run / "last.safetensors"
    width = read_checkpoint(src)[0]["config"]["primitive_hidden"]
    out = tmp_path / "wide"
    train_prior(_tiny_prior_cfg(cache_val, out, steps=1, lr=0.0, warmup_steps=1, init=src, primitive_hidden=2 * width))
    wide, _ = load_prior(out / "last.safetensors", body)
    narrow, _ = load_prior(src, body)
    assert wide.cfg.primitive_hidden == 2 * width
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2, narrow.cfg.num_primitives, narrow.cfg.latent_dim, generator=g)
    beta, t = torch.randn(2, narrow.cfg.shape_dim, generator=g), torch.rand(2, 9, generator=g)
    a, b = narrow.eval().decoder(z, beta, t), wide.eval().decoder(z, beta, t)
    torch.testing.assert_close(b.pose6d, a.pose6d, atol=1e-5, rtol=0)
    torch.testing.assert_close(b.trans, a.trans, atol=1e-5, rtol=0)
    with pytest.raises(PrimocapError, match="may grow it, not shrink it"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "thin", init=src, primitive_hidden=width // 2))
    with pytest.raises(PrimocapError, match="--primitive-hidden must be >= 1"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "none", primitive_hidden=0))


def test_a_prior_trained_on_one_shape_decodes_with_it(prior_run, tmp_path, body):
    """The tiny run's cache has one body shape: the checkpoint records it and loads with the
    decoder fixed to it; a checkpoint without the entry (written before it) decodes with the
    given shape, as it did when it was written, and so does null; a malformed entry is refused."""
    from primocap.data.prepare import MotionCache
    from primocap.train.prior import training_shape

    cfg_path = json.loads((prior_run / "config.json").read_text())["data"]
    shape = training_shape(MotionCache.load(Path(cfg_path)))
    assert shape is not None
    model, meta = load_prior(prior_run / "last.safetensors", body)
    assert meta["decoder_shape"] == pytest.approx(shape.tolist())
    torch.testing.assert_close(model.decoder.fixed_shape, shape)
    for entry, want in (("missing", None), (None, None)):
        m2 = {k: v for k, v in meta.items() if k != "decoder_shape"} | (
            {} if entry == "missing" else {"decoder_shape": entry}
        )
        save_checkpoint(tmp_path / "p.safetensors", model, m2)
        got = load_prior(tmp_path / "p.safetensors", body)[0].decoder.fixed_shape
        assert (got is None) if want is None else torch.equal(got, want)
    save_checkpoint(tmp_path / "bad.safetensors", model, meta | {"decoder_shape": [1.0]})
    with pytest.raises(PrimocapError, match="decoder_shape"):
        load_prior(tmp_path / "bad.safetensors", body)


def test_init_deepens_the_motion_encoder_of_a_shallower_prior(prior_run, cache_val, tmp_path, body):
    """train prior --init with more --motion-encoder-layers encodes as the checkpoint at step 0
    (the new layers start as the identity, and get gradients); fewer are refused; the point-cloud
    encoder keeps the preset's depth."""
    from primocap.model.pointnet import PointCloudEncoder, PointEncoderConfig
    from primocap.train.prior import train_prior

    src = prior_run / "last.safetensors"
    depth = read_checkpoint(src)[0]["config"]["encoder_layers"]
    out = tmp_path / "deep"
    train_prior(
        _tiny_prior_cfg(cache_val, out, steps=1, lr=0.0, warmup_steps=1, init=src, motion_encoder_layers=depth + 2)
    )
    deep, _ = load_prior(out / "last.safetensors", body)
    shallow, _ = load_prior(src, body)
    assert len(deep.encoder.seq.encoder.layers) == depth + 2 == deep.cfg.motion_layers
    assert len(PointCloudEncoder(deep.cfg, PointEncoderConfig()).seq.encoder.layers) == depth
    g = torch.Generator().manual_seed(0)
    J = shallow.cfg.num_joints
    p6, tr, t = torch.randn(2, 9, J, 6, generator=g), torch.randn(2, 9, 3, generator=g), torch.rand(2, 9, generator=g)
    a, b = shallow.eval().encoder(p6, tr, t), deep.eval().encoder(p6, tr, t)
    for x, y in zip(a, b):
        torch.testing.assert_close(y, x, atol=1e-5, rtol=0)
    deep.train().encoder(p6, tr, t)[0].pow(2).sum().backward()
    new = deep.encoder.seq.encoder.layers[depth]
    assert new.linear2.weight.grad.abs().sum() > 0 and new.self_attn.out_proj.weight.grad.abs().sum() > 0
    with pytest.raises(PrimocapError, match="may grow it, not shrink it"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "thin", init=out / "last.safetensors"))
    with pytest.raises(PrimocapError, match="--motion-encoder-layers must be >= 1"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "none", motion_encoder_layers=0))


def test_init_fine_tunes_from_a_checkpoint(prior_run, cache_val, tmp_path, body):
    """--init starts from a checkpoint's weights (step 0, fresh optimiser); a mismatched preset or
    a checkpoint of another kind is refused."""
    from primocap.model.checkpoint import read_checkpoint
    from primocap.train.mapping import train_mapping
    from primocap.train.prior import train_prior

    src = prior_run / "last.safetensors"
    _, w0 = read_checkpoint(src)
    out = tmp_path / "ft"
    train_prior(_tiny_prior_cfg(cache_val, out, steps=1, lr=0.0, warmup_steps=1, init=src))
    _, w1 = read_checkpoint(out / "last.safetensors")
    assert w0.keys() == w1.keys()
    for k in w0:  # lr 0: the weights are exactly the initial checkpoint's
        torch.testing.assert_close(w0[k], w1[k])
    assert _steps(out) == [1]
    with pytest.raises(PrimocapError, match="another model config"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "ft2", preset="ablation-m4", init=src))
    # a field that changes decoding or training only (DECODING_FIELDS, TRAINING_FIELDS) may differ; a size may not
    from primocap.model.config import PriorConfig
    from primocap.model.prior import MotionPrior
    from primocap.train.prior import init_weights

    meta, _ = read_checkpoint(src)
    top = {**meta["config"], "blend_top_k": 2}
    model = MotionPrior(PriorConfig(**top))
    init_weights(model, src, top, body)
    torch.testing.assert_close(model.state_dict()["decoder.segment.0.weight"], w0["decoder.segment.0.weight"])
    init_weights(model, src, {**top, "dropout": 0.3}, body)
    with pytest.raises(PrimocapError, match="another model config"):
        init_weights(model, src, {**top, "latent_dim": top["latent_dim"] + 1}, body)
    drop = tmp_path / "drop"
    train_prior(_tiny_prior_cfg(cache_val, drop, steps=1, lr=0.0, warmup_steps=1, init=src, dropout=0.3))
    assert read_checkpoint(drop / "last.safetensors")[0]["config"]["dropout"] == 0.3
    with pytest.raises(PrimocapError, match="--dropout must lie in"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "drop2", dropout=1.0))
    # the encoder: init from an encoder of the same prior; a prior checkpoint is not an encoder
    enc_run = tmp_path / "map"
    train_mapping(_tiny_mapping_cfg(src, cache_val, enc_run))
    train_mapping(
        _tiny_mapping_cfg(src, cache_val, tmp_path / "map2", lr=0.0, steps=1, init=enc_run / "last.safetensors")
    )
    _, e0 = read_checkpoint(enc_run / "last.safetensors")
    _, e1 = read_checkpoint(tmp_path / "map2" / "last.safetensors")
    for k in e0:
        torch.testing.assert_close(e0[k], e1[k])
    with pytest.raises(PrimocapError, match="not a point-cloud encoder"):
        train_mapping(_tiny_mapping_cfg(src, cache_val, tmp_path / "map3", init=src))


def test_window_sampler_still_windows_hold_one_frame(cache, body):
    from primocap.data.prepare import MotionCache

    c = MotionCache.load(cache)
    norm = Normalisation(frames=16)
    still = WindowSampler(c, "train", body.modelled_indices, norm, seed=3, still=1.0).batch(0, 3)
    moving = WindowSampler(c, "train", body.modelled_indices, norm, seed=3).batch(0, 3)
    torch.testing.assert_close(still.pose6d, still.pose6d[:, :1].expand_as(still.pose6d))
    torch.testing.assert_close(still.trans, still.trans[:, :1].expand_as(still.trans))
    assert (still.t[:, -1] > 0.5).all()  # the timestamps still span the window
    assert not torch.allclose(moving.pose6d, moving.pose6d[:, :1].expand_as(moving.pose6d))


def test_bounce_scales_each_windows_root_height_about_its_mean(cache, body):
    """``bounce`` (2, 2): the window drawn without the option (the same clip, stretch and frames),
    its root height's deviation from the window's mean doubled, its joint angles unchanged."""
    from primocap.data.prepare import MotionCache

    c = MotionCache.load(cache)
    norm = Normalisation(frames=16)
    plain, bouncy = (
        WindowSampler(c, "train", body.modelled_indices, norm, seed=0, mirror=False, bounce=b)
        for b in ((1.0, 1.0), (2.0, 2.0))
    )
    f = plain.window(np.random.default_rng(3))
    b = bouncy.window(np.random.default_rng(3))
    dz_f, dz_b = f[1][:, 2] - f[1][:, 2].mean(), b[1][:, 2] - b[1][:, 2].mean()
    assert float(dz_f.abs().max()) > 1e-3  # the clip's root moves up and down
    torch.testing.assert_close(dz_b, 2 * dz_f, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b[0][:, 1:], f[0][:, 1:])
    torch.testing.assert_close(b[2], f[2])


@pytest.mark.parametrize("bad", [(1.5, 0.5), (0.0, 2.0)])
def test_train_prior_refuses_a_bad_bounce(cache_val, tmp_path, bad):
    from primocap.train.prior import train_prior

    with pytest.raises(PrimocapError, match="--bounce"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "p", bounce=bad))


def test_init_with_another_height_gain_starts_from_the_same_function(prior_run, cache_val, tmp_path, body):
    """train prior --init with --height-gain g encodes as the checkpoint at step 0 (the first
    layer's height column divided by g), while the model reads heights g times larger (naive
    reference: a gain-1 encoder fed heights times g); the gain is refused unless > 0."""
    from primocap.train.prior import train_prior

    src = prior_run / "last.safetensors"
    out = tmp_path / "gain"
    train_prior(_tiny_prior_cfg(cache_val, out, steps=1, lr=0.0, warmup_steps=1, init=src, height_gain=8.0))
    gained, _ = load_prior(out / "last.safetensors", body)
    plain, _ = load_prior(src, body)
    assert gained.cfg.height_gain == 8.0 and plain.cfg.height_gain == 1.0
    g = torch.Generator().manual_seed(0)
    J = plain.cfg.num_joints
    p6, tr, t = torch.randn(2, 9, J, 6, generator=g), torch.randn(2, 9, 3, generator=g), torch.rand(2, 9, generator=g)
    for x, y in zip(plain.eval().encoder(p6, tr, t), gained.eval().encoder(p6, tr, t)):
        torch.testing.assert_close(y, x, atol=1e-5, rtol=0)
    w = gained.encoder.frame[0].weight
    torch.testing.assert_close(w[:, -1] * 8.0, plain.encoder.frame[0].weight[:, -1])
    with torch.no_grad():
        w[:, -1] = plain.encoder.frame[0].weight[:, -1]  # the gain alone: heights read 8 times larger
    up = torch.cat([tr[..., :2], tr[..., 2:] * 8.0], dim=-1)
    for x, y in zip(plain.encoder(p6, up, t), gained.encoder(p6, tr, t)):
        torch.testing.assert_close(y, x, atol=1e-5, rtol=0)
    with pytest.raises(PrimocapError, match="--height-gain must be > 0"):
        train_prior(_tiny_prior_cfg(cache_val, tmp_path / "zero", height_gain=0.0))

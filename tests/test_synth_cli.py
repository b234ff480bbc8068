"""The command line end to end: synth, evaluate, data import, data prepare, and its error handling.

Most commands run in-process through :func:`primocap.cli.main`; a few run as subprocesses
(``python -m primocap.cli``) to check exit codes and what reaches stderr.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from primocap.cli import main
from primocap.data.motion import Motion
from primocap.data.prepare import BANDAI_LICENCE, MotionCache
from primocap.data.synth import GT_FPS, camera_positions
from primocap.geometry.rotations import rotation_z
from primocap.io.pointclouds import read_sequence

SYNTH_ARGS = ["--duration", "2", "--points", "500", "--fps", "10"]
N_FRAMES = 21  # 2 s at 10 fps, both ends included
N_GT = 61  # 2 s at 30 fps

#: printed by NVIDIA warp (imported by Anny) on machines without a CUDA driver; not ours
ENV_NOISE = ("Warp CUDA warning",)


def run_cli(*args, timeout=120):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, "-m", "primocap.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def stderr_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip() and not line.startswith(ENV_NOISE)]


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


#: the shipped sample clip (CMU 01_03, ASF skeleton, 120 fps): these tests need nothing beside the clone
SAMPLE = Path(__file__).resolve().parents[1] / "src" / "primocap" / "assets" / "samples" / "01_03.bvh"


@pytest.fixture(scope="module")
def clip() -> Path:
    return SAMPLE


@pytest.fixture(scope="module")
def synth_dir(clip, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "seed0"
    assert main(["synth", str(clip), "--out", str(out), *SYNTH_ARGS, "--seed", "0"]) == 0
    return out


def synth(clip, out, *extra) -> Path:
    assert main(["synth", str(clip), "--out", str(out), *SYNTH_ARGS, *extra]) == 0
    return out


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], n)
    return vn / np.linalg.norm(vn, axis=1, keepdims=True).clip(1e-12)


def facing_fraction(seq, gt, views: int) -> float:
    """Mean fraction of points whose surface normal faces at least one of the synth cameras."""
    F = gt["faces"].astype(np.int64)
    fr = []
    for k, p in enumerate(seq.points):
        V = gt["vertices"][3 * k].astype(np.float64)  # GT at 30 fps: input frame k is GT frame 3k
        _, i = cKDTree(V).query(p)
        n = vertex_normals(V, F)[i]
        cams = camera_positions(views, V.mean(0))
        facing = np.zeros(len(p), bool)
        for c in cams:
            facing |= ((c - p) * n).sum(1) > 0
        fr.append(facing.mean())
    return float(np.mean(fr))


# ------------------------------------------------------------------------- synth
def test_synth_writes_sequence_and_ground_truth(synth_dir):
    names = sorted(p.name for p in synth_dir.iterdir())
    assert [n for n in names if n.endswith(".ply")] == [f"frame_{i:05d}.ply" for i in range(N_FRAMES)]
    assert {"timestamps.txt", "ground_truth.npz", "LICENCE.txt"} <= set(names)
    assert not [n for n in names if n.startswith(".")]  # no temporary left behind
    seq = read_sequence(synth_dir)
    assert seq.num_frames == N_FRAMES
    assert (seq.lengths == 500).all()
    np.testing.assert_allclose(seq.timestamps, np.arange(N_FRAMES) / 10, atol=1e-9)
    with np.load(synth_dir / "ground_truth.npz", allow_pickle=False) as d:
        gt = {k: d[k] for k in d.files}
    assert gt["vertices"].shape == (N_GT, 13718, 3) and gt["joints"].shape == (N_GT, 31, 3)
    assert gt["rotations"].shape == (N_GT, 31, 3, 3) and gt["poses"].shape == (N_GT, 93)
    np.testing.assert_allclose(np.diff(gt["timestamps"]), 1 / GT_FPS, atol=1e-9)
    np.testing.assert_allclose(gt["input_timestamps"], seq.timestamps)
    assert str(gt["body_model"]) == "anny-cmu_mb" and int(gt["faces"].max()) == 13717
    assert "01_03.bvh" in str(gt["source"])
    # the points lie on the ground-truth surface of the same instant
    for k in (0, 10, 20):
        d, _ = cKDTree(gt["vertices"][3 * k]).query(seq.points[k])
        assert np.median(d) < 0.015 and d.max() < 0.05
    # feet on the ground, body upright
    assert abs(float(gt["vertices"][..., 2].min())) < 0.05
    assert 1.4 < float(np.ptp(gt["vertices"][0, :, 2])) < 2.1
    m = Motion.load(synth_dir / "ground_truth.npz")
    assert m.num_frames == N_GT and m.body_id == "anny-cmu_mb"


def test_synth_is_deterministic(clip, synth_dir, tmp_path):
    ref = read_sequence(synth_dir)
    same = read_sequence(synth(clip, tmp_path / "again", "--seed", "0"))
    other = read_sequence(synth(clip, tmp_path / "other", "--seed", "1"))
    for a, b in zip(ref.points, same.points):
        np.testing.assert_array_equal(a, b)
    assert all(not np.array_equal(a, b) for a, b in zip(ref.points, other.points))
    np.testing.assert_array_equal(ref.timestamps, other.timestamps)
    # the ground truth does not depend on the seed
    with np.load(synth_dir / "ground_truth.npz") as a, np.load(tmp_path / "other" / "ground_truth.npz") as b:
        np.testing.assert_array_equal(a["vertices"], b["vertices"])


def test_synth_views(clip, synth_dir, tmp_path):
    out = synth(clip, tmp_path / "views2", "--views", "2", "--seed", "0")
    seq = read_sequence(out)
    assert seq.num_frames == N_FRAMES
    assert (seq.lengths <= 500).all() and (seq.lengths > 100).all()
    with np.load(synth_dir / "ground_truth.npz") as d:
        gt = {k: d[k] for k in ("vertices", "faces")}
    assert facing_fraction(seq, gt, 2) > 0.9


def test_synth_single_view_keeps_the_camera_side(clip, synth_dir, tmp_path):
    seq = read_sequence(synth(clip, tmp_path / "views1", "--views", "1", "--seed", "0"))
    full = read_sequence(synth_dir)
    with np.load(synth_dir / "ground_truth.npz") as d:
        gt = {k: d[k] for k in ("vertices", "faces")}
    assert facing_fraction(full, gt, 1) < 0.6  # about half of a closed surface faces one camera
    assert facing_fraction(seq, gt, 1) > 0.9


def test_synth_noise_changes_points(clip, synth_dir, tmp_path):
    noisy = read_sequence(synth(clip, tmp_path / "noisy", "--seed", "0", "--noise-mm", "10"))
    ref = read_sequence(synth_dir)
    d = np.linalg.norm(noisy.points[0] - ref.points[0], axis=1)
    assert 0.005 < np.median(d) < 0.03


# ------------------------------------------------------------------------- evaluate
def test_evaluate_ground_truth_against_itself(synth_dir, capsys):
    gt = synth_dir / "ground_truth.npz"
    capsys.readouterr()
    assert main(["evaluate", str(gt), "--gt", str(gt), "--json"]) == 0
    out = last_json(capsys.readouterr().out)
    assert out["chamfer_mm"] < 1e-3
    assert out["vertex_error_mm"] < 1e-3 and out["mpjpe_mm"] < 1e-3 and out["vertex_error_area_mm"] < 1e-3
    assert out["root_deg"] < 0.05  # float32 rotations: the angle near 0 is ill-conditioned
    assert out["frames"] == N_GT


def test_evaluate_turned_result_reports_the_root_angle(synth_dir, tmp_path, capsys):
    """A result turned by 150 degrees about the vertical reads 150 in ``root_deg``."""
    gt = synth_dir / "ground_truth.npz"
    m = Motion.load(gt)
    Rz = rotation_z(torch.tensor(np.radians(150))).numpy().astype(np.float32)
    m.rotations = m.rotations.copy()
    m.rotations[:, 0] = Rz @ m.rotations[:, 0]
    capsys.readouterr()
    assert main(["evaluate", str(m.save(tmp_path / "turned.npz")), "--gt", str(gt), "--json"]) == 0
    assert last_json(capsys.readouterr().out)["root_deg"] == pytest.approx(150.0, abs=0.1)


def test_evaluate_shifted_result(synth_dir, tmp_path, capsys):
    gt = synth_dir / "ground_truth.npz"
    m = Motion.load(gt)
    m.trans = m.trans + np.array([0.03, 0.0, 0.04], np.float32)  # 5 cm
    res = m.save(tmp_path / "shifted.npz")
    capsys.readouterr()
    assert main(["evaluate", str(res), "--gt", str(gt), "--json"]) == 0
    out = last_json(capsys.readouterr().out)
    assert out["vertex_error_mm"] == pytest.approx(50.0, abs=0.5)
    assert out["vertex_error_area_mm"] == pytest.approx(50.0, abs=0.5)  # a rigid shift: every weighting agrees
    assert out["mpjpe_mm"] == pytest.approx(50.0, abs=0.5)
    assert 1.0 < out["chamfer_mm"] < 50.0
    # plain-text output names each metric
    assert main(["evaluate", str(res), "--gt", str(gt)]) == 0
    text = capsys.readouterr().out
    for key in ("chamfer_mm", "vertex_error_mm", "mpjpe_mm", "frames"):
        assert key in text


# ------------------------------------------------------------------------- data import / prepare
def test_data_import(cmu_dev, tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["data", "import", str(cmu_dev / "01_01.bvh"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "joint map: cmu" in text and "wrote" in text
    with np.load(out, allow_pickle=False) as d:
        assert d["rotations"].shape[1:] == (31, 3, 3)
    m = Motion.load(out)
    assert m.body_id == "anny-cmu_mb" and len(m.joint_names) == 31 and m.num_frames > 1000
    np.testing.assert_allclose(np.diff(m.timestamps), 1 / 120, rtol=1e-4)


def test_data_prepare(cmu_dev, tmp_path, capsys):
    out = tmp_path / "cache"
    srcs = [cmu_dev / "01_01.bvh", cmu_dev / "Boxing_Toes.bvh"]
    assert main(["data", "prepare", *map(str, srcs), "--out", str(out), "--workers", "1"]) == 0
    assert "2 clips" in capsys.readouterr().out
    c = MotionCache.load(out)
    assert [clip["name"] for clip in c.clips] == ["01_01.bvh", "Boxing_Toes.bvh"]
    assert [clip["split"] for clip in c.clips] == ["train", "train"]
    assert c.meta["body_model"] == "anny-cmu_mb" and len(c.meta["joint_names"]) == 31
    assert c.offsets[0] == 0 and c.offsets[-1] == len(c.trans) == len(c.rot6d) == len(c.times)
    assert c.rot6d.shape[1:] == (31, 6) and c.shapes.shape == (2, 6)
    rot, tr, t, sh = c.clip(1)
    assert rot.shape == (c.clips[1]["frames"], 31, 3, 3) and float(t[0]) == 0.0
    assert c.clips[1]["fps"] == pytest.approx(100.0, rel=1e-3)
    # float16 6D storage stays close to the direct import
    ref = Motion.load(_import(cmu_dev / "01_01.bvh", tmp_path / "ref.npz"))
    m = c.motion(0)
    assert m.num_frames == ref.num_frames
    assert np.abs(m.rotations - ref.rotations).max() < 5e-3
    np.testing.assert_allclose(m.trans, ref.trans, atol=1e-5)


def _import(src, out):
    assert main(["data", "import", str(src), "--out", str(out)]) == 0
    return out


def test_data_prepare_bandai_splits(bandai_files, tmp_path):
    out = tmp_path / "cache"
    assert main(["data", "prepare", *map(str, bandai_files.values()), "--out", str(out), "--workers", "1"]) == 0
    c = MotionCache.load(out)
    splits = {clip["name"]: clip["split"] for clip in c.clips}
    assert splits == {
        "dataset-1_kick_normal_001.bvh": "train",
        "dataset-1_run_chimpira_001.bvh": "test",
        "dataset-1_walk_happy_001.bvh": "val",
        "dataset-2_raise-up-both-hands_active_001.bvh": "train",
    }
    assert c.meta["licence"] == [BANDAI_LICENCE]
    assert c.clip_indices("test") == [1] and len(c.clip_indices(None)) == 4


# ------------------------------------------------------------------------- errors
def test_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "m.npz"
    out.write_text("keep me")
    rc = main(["data", "import", str(SAMPLE), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--force" in err and str(out) in err
    assert out.read_text() == "keep me"
    # synth refuses an existing folder before doing any work
    d = tmp_path / "synth"
    d.mkdir()
    (d / "mine.txt").write_text("x")
    assert main(["synth", str(SAMPLE), "--out", str(d), *SYNTH_ARGS]) == 2
    assert "--force" in capsys.readouterr().err
    assert sorted(p.name for p in d.iterdir()) == ["mine.txt"]
    # prepare too
    assert main(["data", "prepare", str(SAMPLE), "--out", str(d), "--workers", "1"]) == 2
    assert "--force" in capsys.readouterr().err


def test_force_overwrites(tmp_path):
    out = tmp_path / "m.npz"
    out.write_text("old")
    assert main(["data", "import", str(SAMPLE), "--out", str(out), "--force"]) == 0
    assert Motion.load(out).num_frames > 100


def test_import_says_once_that_it_left_out_the_calibration_frame(tmp_path, capsys, recwarn):
    """The sample's calibration frame: one line on stdout naming the option that keeps it, no
    warning besides; with the option, the frame is kept and nothing is said."""
    out = tmp_path / "m.npz"
    assert main(["data", "import", str(SAMPLE), "--out", str(out)]) == 0
    said = capsys.readouterr()
    assert said.out.count("calibration pose") == 1 and "--keep-calibration" in said.out
    assert "calibration" not in said.err and not [w for w in recwarn if "calibration" in str(w.message)]
    kept = tmp_path / "k.npz"
    assert main(["data", "import", str(SAMPLE), "--out", str(kept), "--keep-calibration"]) == 0
    assert "calibration" not in capsys.readouterr().out
    assert Motion.load(kept).num_frames == Motion.load(out).num_frames + 1


def test_missing_input_in_process(tmp_path, capsys):
    missing = tmp_path / "nope.bvh"
    assert main(["data", "import", str(missing), "--out", str(tmp_path / "m.npz")]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "not found" in err
    assert not (tmp_path / "m.npz").exists()
    assert main(["evaluate", str(tmp_path / "r.npz"), "--gt", str(tmp_path / "g.npz")]) == 2
    assert "not found" in capsys.readouterr().err


def test_unknown_command_and_help(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command" in capsys.readouterr().err
    assert main([]) == 0 and "synth" in capsys.readouterr().out
    assert main(["--help"]) == 0


def test_subprocess_missing_input(tmp_path):
    missing = tmp_path / "missing.bvh"
    r = run_cli("synth", missing, "--out", tmp_path / "out", *SYNTH_ARGS)
    assert r.returncode == 2
    lines = stderr_lines(r.stderr)
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("primocap synth: error:") and str(missing) in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


def test_subprocess_refuses_to_overwrite(tmp_path):
    out = tmp_path / "m.npz"
    out.write_bytes(b"precious")
    r = run_cli("data", "import", SAMPLE, "--out", out)
    assert r.returncode == 2
    lines = stderr_lines(r.stderr)
    assert len(lines) == 1 and "--force" in lines[0] and str(out) in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert out.read_bytes() == b"precious"


def test_subprocess_debug_shows_traceback(tmp_path):
    missing = tmp_path / "missing.bvh"
    r = run_cli("data", "import", missing, "--out", tmp_path / "m.npz", "--debug")
    assert r.returncode != 0
    assert "Traceback" in r.stderr and "PrimocapError" in r.stderr and str(missing) in r.stderr


@pytest.mark.slow
def test_subprocess_evaluate_json_stdout_is_pure_json(synth_dir):
    gt = synth_dir / "ground_truth.npz"
    r = run_cli("evaluate", gt, "--gt", gt, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)  # nothing but the JSON object on stdout (warp's log lines silenced)
    assert out["chamfer_mm"] < 1e-3
    assert not stderr_lines(r.stderr), r.stderr


def test_help_lists_every_command_in_one_sentence(capsys):
    """``primocap --help``: one line per command, a sentence (no dataclass repr, not cut short)."""
    from primocap.cli import COMMANDS

    assert main(["--help"]) == 0
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("  ")]
    assert len(lines) == len(COMMANDS)
    for name, line in zip(COMMANDS, lines):
        text = line[2:].removeprefix(name).strip()
        assert text.endswith(".") and "Config(" not in text and len(line) <= 120, line


def test_progress_bars_quiet_when_not_a_terminal(tmp_path):
    """Logs get no progress-bar lines: ``data prepare`` writing to a pipe prints its summary only."""
    import os
    import subprocess
    import sys

    from primocap.model.shipped import ASSETS

    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "primocap.cli",
            "data",
            "prepare",
            str(ASSETS / "samples" / "01_03.bvh"),
            "--out",
            str(tmp_path / "c"),
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "retargeting" not in r.stderr and "it/s" not in r.stderr and "clip/s" not in r.stderr, r.stderr


def test_synth_shape_phenotypes_and_random(clip, synth_dir, tmp_path, capsys):
    """``--shape``: the ground truth has the asked phenotypes, stands on the ground, and the
    height error of ``evaluate`` sees the difference; ``random`` is reproducible from --seed."""
    from primocap.body.anny import PHENOTYPE_LABELS, beta_to_phenotype

    heavy = synth(clip, tmp_path / "heavy", "--seed", "0", "--shape", "weight=0.95,height=0.1,gender=1")
    gt = np.load(heavy / "ground_truth.npz")
    ph = beta_to_phenotype(torch.as_tensor(gt["shape"], dtype=torch.float64)).numpy()
    for name, v in (("weight", 0.95), ("height", 0.1), ("gender", 1.0)):
        assert ph[PHENOTYPE_LABELS.index(name)] == pytest.approx(v, abs=1e-3)
    assert abs(np.percentile(gt["vertices"][..., 2].min(1), 2)) < 0.01  # on the ground
    capsys.readouterr()
    assert (
        main(["evaluate", str(synth_dir / "ground_truth.npz"), "--gt", str(heavy / "ground_truth.npz"), "--json"]) == 0
    )
    out = last_json(capsys.readouterr().out)
    assert out["height_error_mm"] > 100
    assert out["root_deg"] < 0.05  # the same motion on another body
    a = np.load(synth(clip, tmp_path / "r1", "--seed", "3", "--shape", "random") / "ground_truth.npz")["shape"]
    b = np.load(synth(clip, tmp_path / "r2", "--seed", "3", "--shape", "random") / "ground_truth.npz")["shape"]
    c = np.load(synth(clip, tmp_path / "r3", "--seed", "4", "--shape", "random") / "ground_truth.npz")["shape"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    for bad, msg in (("size=0.3", "unknown phenotype"), ("weight=1.5", "must be in"), ("weight=x", "needs a value")):
        assert main(["synth", str(clip), "--out", str(tmp_path / "bad"), *SYNTH_ARGS, "--shape", bad]) == 2
        assert msg in capsys.readouterr().err

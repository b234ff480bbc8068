"""Scene clean-up: floor planes and clutter dropped, the person kept, clean clouds untouched."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from primocap.geometry.scene import SceneCleaner, clean_scene, fit_ground_plane


@pytest.fixture(scope="module")
def body_frames(anny_full):
    """Clouds of the shipped sample clip: 1,000 points per frame (5 frames) and 100 (5 frames)."""
    from primocap.cli import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.model.shipped import ASSETS

    motion = load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_full)
    dense, _ = synthesize(motion, anny_full, SynthSettings(points=1000, fps=5, duration=0.8, seed=0))
    sparse, _ = synthesize(motion, anny_full, SynthSettings(points=100, fps=5, duration=0.8, seed=1))
    return list(dense.points), list(sparse.points)


def test_clean_clouds_come_through_untouched(body_frames):
    for frames in body_frames:
        out, rep = clean_scene(frames)
        assert rep.floor is None and rep.dropped_floor == 0 and rep.dropped_far == 0
        for a, b in zip(frames, out):
            np.testing.assert_array_equal(a, b)


def test_floor_and_clutter_dropped_person_kept(body_frames):
    from primocap.data.synth import SynthSettings, make_scene, scene_points

    frames = body_frames[0]
    s = SynthSettings(points=1000, floor=True, clutter=3, seed=0)
    scene = make_scene(np.concatenate(frames), s, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    mixed, is_body = [], []
    for p in frames:
        q = scene_points(scene, s, rng)
        pts = np.concatenate([p, q]) + rng.normal(0, 0.005, (len(p) + len(q), 3))  # 5 mm noise on everything
        mixed.append(pts.astype(np.float32))
        is_body.append(np.r_[np.ones(len(p), bool), np.zeros(len(q), bool)])
    out, rep = clean_scene(mixed)
    assert rep.floor is not None and rep.floor.normal[2] > 0.999
    kept_body = kept_scene = n_body = n_scene = 0
    for pts, lab, o in zip(mixed, is_body, out):
        keep = (np.abs(pts[:, None] - o[None]).sum(-1) == 0).any(1)  # which input points came through
        kept_body += keep[lab].sum()
        kept_scene += keep[~lab].sum()
        n_body += lab.sum()
        n_scene += (~lab).sum()
    assert kept_body >= 0.99 * n_body, kept_body / n_body
    assert kept_scene <= 0.01 * n_scene, kept_scene / n_scene
    assert rep.dropped_floor + rep.dropped_far == sum(len(p) for p in mixed) - sum(len(o) for o in out)


def test_tilted_floor_gives_its_normal():
    rng = np.random.default_rng(0)
    a = np.radians(20)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    floor = np.c_[rng.uniform(-2, 2, (3000, 2)), np.zeros(3000)]
    person = np.c_[rng.normal(0, 0.15, (2000, 2)), rng.uniform(0.05, 1.8, 2000)]
    plane = fit_ground_plane(np.concatenate([floor, person]) @ R.T, rng)
    assert plane is not None and plane.normal @ (R @ [0, 0, 1.0]) > 0.999


def test_report_counts_a_frame_once():
    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(-2, 2, (3000, 2)), np.zeros(3000)]
    person = np.c_[rng.normal(0, 0.15, (2000, 2)), rng.uniform(0.05, 1.8, 2000)]
    f = np.concatenate([floor, person]).astype(np.float32)
    c = SceneCleaner.fit([f])
    a = c(f, 0)
    b = c(f, 0)
    np.testing.assert_array_equal(a, b)
    assert c.report.total == len(f) and c.report.dropped_floor >= 2990


@pytest.mark.slow
def test_cli_capture_crops_the_scene(tmp_path):
    from primocap.model.shipped import ASSETS

    def cli(*a):
        r = subprocess.run([sys.executable, "-m", "primocap.cli", *map(str, a)], capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    out = tmp_path / "s"
    cli("synth", ASSETS / "samples" / "01_03.bvh", "--out", out, "--points", 300, "--fps", 5, "--duration", 1.0, "--floor", "--clutter", 2)
    r = cli("capture", out, "--out", tmp_path / "r.npz", "--iters", 3, "--refine-iters", 3, "--json")
    assert "scene clean-up: floor found" in r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["floor_found"] and summary["dropped_floor_points"] > 5 * 150 and summary["dropped_far_points"] > 0
    r = cli("capture", out, "--out", tmp_path / "r2.npz", "--iters", 3, "--refine-iters", 3, "--json", "--no-crop")
    assert "floor_found" not in r.stdout

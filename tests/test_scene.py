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
    from primocap.data.load import load_motion_any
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
        r = subprocess.run(
            [sys.executable, "-m", "primocap.cli", *map(str, a)], capture_output=True, text=True, timeout=900
        )
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    out = tmp_path / "s"
    cli(
        "synth",
        ASSETS / "samples" / "01_03.bvh",
        "--out",
        out,
        "--points",
        300,
        "--fps",
        5,
        "--duration",
        1.0,
        "--floor",
        "--clutter",
        2,
    )
    r = cli("capture", out, "--out", tmp_path / "r.npz", "--iters", 3, "--refine-iters", 3, "--json")
    assert "scene clean-up: floor found" in r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["floor_found"] and summary["dropped_floor_points"] > 5 * 150 and summary["dropped_far_points"] > 0
    assert summary["input_points"] > summary["dropped_floor_points"] + summary["dropped_far_points"] + 5 * 250
    assert summary["patches"] == []  # 1 s: no stretch to fit again in a shorter window
    r = cli("capture", out, "--out", tmp_path / "r2.npz", "--iters", 3, "--refine-iters", 3, "--json", "--no-crop")
    assert "floor_found" not in r.stdout


@pytest.mark.parametrize("up", ["x", "y", "z", "-x", "-y", "-z", "auto"])
def test_up_rotation_takes_the_axis_to_z(up):
    from primocap.geometry.scene import UP_AXES, up_rotation

    Q = up_rotation(up, None)
    np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Q) == pytest.approx(1.0)
    a = np.array(UP_AXES.get(up, (0, 0, 1)), float)
    np.testing.assert_allclose(Q @ a, [0, 0, 1], atol=1e-12)


def test_up_rotation_bad_axis():
    from primocap.errors import PrimocapError
    from primocap.geometry.scene import up_rotation

    with pytest.raises(PrimocapError, match="--up must be"):
        up_rotation("w", None)


def test_result_in_input_frame_turns_every_vertex(anny_decimated):
    import torch

    from primocap.capture.capture import CaptureResult, in_input_frame
    from primocap.geometry.rotations import axis_angle_to_rotmat
    from primocap.geometry.scene import rotation_onto_z

    body = anny_decimated
    g = torch.Generator().manual_seed(0)
    R = axis_angle_to_rotmat(torch.randn(3, body.num_joints, 3, generator=g) * 0.2).numpy()
    T = torch.randn(3, 3, generator=g).numpy() * 0.3
    shape = np.array([0.1, 0.0, -0.2, 0.3, 0.0, 0.1], np.float32)
    res = CaptureResult(np.arange(3) / 30, R, T, shape, np.zeros((1, 1, 1)), np.zeros(1), np.ones(1), 0.0, 0.0, 0.0, 3)
    Q = rotation_onto_z(np.array([0.3, 1.0, 0.2]))
    back = in_input_frame(res, body, Q)
    with torch.no_grad():
        v = body(torch.as_tensor(shape)[None], torch.as_tensor(R), torch.as_tensor(T)).vertices.double().numpy()
        w = (
            body(torch.as_tensor(shape)[None], torch.as_tensor(back.rotations), torch.as_tensor(back.trans))
            .vertices.double()
            .numpy()
        )
    np.testing.assert_allclose(w, v @ Q, atol=1e-5)  # rows: Q^T v


@pytest.mark.slow
def test_cli_capture_y_up_and_tilted_clouds_match_z_up(tmp_path):
    """The same cloud given Z up, Y up (``--up y``) and tilted by 20 degrees over a floor (``--up
    auto``) gives the same capture in its own frame. Y up is exact (the surfaces within 1 mm);
    the tilted input differs by float rounding only (1e-5 m), which the fit's discrete choices
    (heading and unfold probes) amplify on this sparse input: bounded at 35 mm (a result left in
    the upright frame would be hundreds of mm off); ``benchmarks/up_axis.py`` measures 1000 points."""
    from primocap.geometry.scene import rotation_onto_z
    from primocap.io.pointclouds import read_sequence, write_sequence
    from primocap.model.shipped import ASSETS

    def cli(*a):
        r = subprocess.run(
            [sys.executable, "-m", "primocap.cli", *map(str, a)], capture_output=True, text=True, timeout=900
        )
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    src = tmp_path / "s"
    cli(
        "synth",
        ASSETS / "samples" / "01_03.bvh",
        "--out",
        src,
        "--points",
        300,
        "--fps",
        5,
        "--duration",
        1.0,
        "--floor",
    )
    seq = read_sequence(src)
    a = np.radians(20)
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    y_up = rotation_onto_z(np.array([0.0, 1.0, 0.0])).T  # z -> y
    cases = {"z": (np.eye(3), "z"), "y": (y_up, "y"), "tilt": (tilt, "auto")}
    verts = {}
    from primocap.body.anny import AnnyBody
    from primocap.evaluate.evaluate import load_result_motion

    body = AnnyBody("decimated")
    import torch

    for name, (M, up) in cases.items():
        d = tmp_path / name
        write_sequence(d, seq.mapped(lambda p, i: (p.astype(np.float64) @ M.T).astype(np.float32)), format="ply")
        out = tmp_path / f"{name}.npz"
        cli("capture", d, "--out", out, "--iters", 10, "--refine-iters", 10, "--up", up)
        m = load_result_motion(out)
        with torch.no_grad():
            v = body(
                torch.as_tensor(m.shape)[None], *[torch.as_tensor(x) for x in (m.rotations, m.trans)]
            ).vertices.numpy()
        verts[name] = v @ M  # back into the Z-up frame (rows: M^T v)
    from scipy.spatial import cKDTree

    for name, bound in (("y", 1e-3), ("tilt", 35e-3)):
        cd = [
            0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())
            for a, b in zip(verts[name], verts["z"])
        ]
        assert np.mean(cd) < bound, (name, np.mean(cd))


def test_person_cluster_splits_a_cluster_too_wide_for_a_person():
    """A person (a 1.7 m cylinder) whom a box within the linkage joins to a long bar (the union
    3 m wide) and a smaller box elsewhere: the wide union is split at a finer linkage and the
    person is kept, not the lone box (which was kept when wide clusters were only skipped)."""
    from primocap.geometry.scene import person_cluster

    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 1000)
    person = np.c_[0.2 * np.cos(a), 0.2 * np.sin(a), rng.uniform(0, 1.7, 1000)]
    box = rng.uniform(0, 0.3, (100, 3)) + [0.6, -0.15, 0.2]  # 0.4 m from the person
    bar = np.c_[np.linspace(1.3, 2.8, 150), np.zeros(150), np.full(150, 0.5)]  # 0.4 m from the box
    lone = rng.uniform(0, 0.3, (200, 3)) + [0.0, 5.0, 0.0]
    pts = np.concatenate([person, box, bar, lone])
    keep = person_cluster(pts, 0.5, np.random.default_rng(1))
    assert keep[:1000].all() and not keep[1000:].any()

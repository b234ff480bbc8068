"""Depth images as input: camera files, back-projection, several cameras, synth and capture end to end."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from primocap.errors import PrimocapError
from primocap.io.depth import DepthCamera, look_at, read_depth_sequence, render_depth, write_depth_folder
from primocap.io.pointclouds import read_sequence


def _camera_dir(tmp_path, cam: DepthCamera, depths, times, name="cam"):
    return write_depth_folder(tmp_path / name, cam, depths, times)


def test_backprojection_reproduces_known_points(tmp_path):
    """Points placed at pixel centres, written as millimetre PNGs, come back within 1 mm."""
    cam = look_at([0.5, -3.0, 1.2], [0.0, 0.0, 1.0], width=64, height=48)
    rng = np.random.default_rng(0)
    u = rng.integers(0, 64, 200)
    v = rng.integers(0, 48, 200)
    d = rng.uniform(1.0, 5.0, 200)
    depth = np.zeros((48, 64))
    depth[v, u] = d
    keep = depth[v, u] == d  # the last write wins where pixels repeat
    u, v, d = u[keep], v[keep], d[keep]
    # naive reference: the ray through the pixel centre, scaled to depth d, in world coordinates
    M = cam.camera_to_world
    ref = []
    for ui, vi, di in zip(u, v, d):
        x = np.array([(ui - cam.cx) / cam.fx * di, (vi - cam.cy) / cam.fy * di, di, 1.0])
        ref.append((M @ x)[:3])
    ref = np.array(ref)
    folder = _camera_dir(tmp_path, cam, [depth, depth], [0.0, 0.1])
    seq = read_sequence(folder)
    assert seq.num_frames == 2 and np.allclose(seq.timestamps, [0.0, 0.1])
    pts = seq.points[0]
    assert len(pts) == len(np.unique(v * 64 + u))
    dist = np.linalg.norm(pts[:, None] - ref[None], axis=-1).min(1)
    assert dist.max() < 1e-3
    # float .npy frames in metres are exact
    np.save(folder / "depth_00000.npy", depth)
    (folder / "depth_00000.png").unlink()
    (folder / "depth_00001.png").unlink()
    (folder / "timestamps.txt").write_text("0.0\n")
    seq = read_depth_sequence(folder)
    dist = np.linalg.norm(seq.points[0][:, None] - ref[None], axis=-1).min(1)
    assert dist.max() < 1e-5


def test_camera_to_world_convention():
    """The documented horizontal camera: at (0, -3, 1.2), looking along +y; image down is world -z."""
    cam = look_at([0.0, -3.0, 1.2], [0.0, 0.0, 1.2])
    np.testing.assert_allclose(
        cam.camera_to_world, [[1, 0, 0, 0], [0, 0, 1, -3], [0, -1, 0, 1.2], [0, 0, 0, 1]], atol=1e-12
    )
    u, v, z = cam.project(np.array([[0.0, 0.0, 1.2], [0.0, 0.0, 2.0]]))
    assert z[0] == pytest.approx(3.0) and u[0] == pytest.approx(cam.cx) and v[0] == pytest.approx(cam.cy)
    assert v[1] < cam.cy  # higher in the world is higher in the image (smaller row)


def test_several_cameras_merge_per_timestamp(tmp_path):
    a = look_at([0.0, -3.0, 1.2], [0.0, 0.0, 1.0], width=16, height=12)
    b = look_at([3.0, 0.0, 1.2], [0.0, 0.0, 1.0], width=16, height=12)
    da, db = np.full((12, 16), 2.0), np.zeros((12, 16))
    db[:3, :4] = 2.5
    _camera_dir(tmp_path / "rig", a, [da, da], [0.0, 0.1], name="cam0")
    _camera_dir(tmp_path / "rig", b, [db, db], [0.1, 0.2], name="cam1")
    seq = read_sequence(tmp_path / "rig")
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2])
    assert list(seq.lengths) == [192, 192 + 12, 12]
    assert "cam0" in seq.frame_names[1] and "cam1" in seq.frame_names[1]


@pytest.mark.parametrize(
    "content, match",
    [
        ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4}, "lacks height"),
        ({"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4}, "fx must be positive"),
        ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4.5, "height": 4}, "width must be a positive whole number"),
        (
            {
                "fx": 1,
                "fy": 1,
                "cx": 0,
                "cy": 0,
                "width": 4,
                "height": 4,
                "camera_to_world": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
            },
            "rigid",
        ),
        ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4, "camera_to_world": [1, 2, 3]}, "4x4"),
        ("[1, 2]", "JSON object"),
    ],
)
def test_bad_camera_files(tmp_path, content, match):
    p = tmp_path / "camera.json"
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(PrimocapError, match=match) as e:
        DepthCamera.load(p)
    assert "camera.json" in str(e.value)


def test_depth_frame_of_the_wrong_size_and_units_refused(tmp_path):
    cam = look_at([0.0, -3.0, 1.2], [0.0, 0.0, 1.0], width=16, height=12)
    folder = _camera_dir(tmp_path, cam, [np.full((12, 16), 2.0)] * 2, [0.0, 0.1])
    np.save(folder / "depth_00001.npy", np.ones((5, 5)))
    (folder / "depth_00001.png").unlink()
    with pytest.raises(PrimocapError, match="5x5 pixels, camera.json says 16x12"):
        read_sequence(folder)
    with pytest.raises(PrimocapError, match="depth_scale"):
        read_sequence(folder, units="mm")


def test_render_depth_nearest_surface_wins():
    cam = look_at([0.0, -3.0, 1.0], [0.0, 0.0, 1.0], width=32, height=24)
    g = np.random.default_rng(1)
    xz = g.uniform(-0.5, 0.5, (20000, 2))
    front = np.stack([xz[:, 0], np.full(20000, -1.0), xz[:, 1] + 1.0], -1)  # 2 m from the camera
    back = front + [0.0, 1.0, 0.0]  # 3 m, hidden behind
    d = render_depth(cam, np.concatenate([back, front]))
    seen = d[d > 0]
    assert len(seen) > 50 and np.allclose(seen, 2.0, atol=1e-6)


@pytest.mark.slow
def test_synth_depth_cameras_and_capture_end_to_end(tmp_path):
    """``synth --depth-cameras`` writes depth folders whose points lie on the true surface; the
    CLI captures them (one camera and four) and ``evaluate`` scores the result."""
    from primocap.model.shipped import ASSETS

    env_args = dict(capture_output=True, text=True, timeout=900)

    def cli(*a):
        r = subprocess.run([sys.executable, "-m", "primocap.cli", *map(str, a)], **env_args)
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    for k in (1, 4):
        out = tmp_path / f"synth{k}"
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
            "--depth-cameras",
            k,
        )
        cams = sorted((out / "depth").iterdir())
        assert len(cams) == k and all((c / "camera.json").is_file() for c in cams)
        seq = read_sequence(out / "depth")
        gt = np.load(out / "ground_truth.npz")
        t_gt = gt["timestamps"] - gt["timestamps"][0]
        i = int(np.abs(t_gt - (seq.timestamps[0] - seq.timestamps[0])).argmin())
        V = gt["vertices"][i]
        p = seq.points[0]
        d = np.linalg.norm(p[:, None] - V[None, ::4], axis=-1).min(1)  # to every 4th vertex: an upper bound
        assert len(p) > 500 and np.median(d) < 0.02, np.median(d)
        res = tmp_path / f"res{k}.npz"
        cli("capture", out / "depth", "--out", res, "--iters", 5, "--refine-iters", 5, "--fps", 10)
        ev = json.loads(cli("evaluate", res, "--gt", out / "ground_truth.npz", "--json").stdout)
        assert np.isfinite(ev["vertex_error_mm"]) and ev["vertex_error_mm"] < 400

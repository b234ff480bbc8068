"""The demo end to end with the shipped weights, the live (viser) viewer and MP4 renders."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest


def _cli(*args, timeout=600, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, "-m", "primocap.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
        **kw,
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "d"
    r = _cli("demo", "--out", out, "--duration", "1.5", "--iters", "4", "--refine-iters", "4")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "numbers (mm)" in r.stdout
    return out


@pytest.mark.slow
def test_demo_writes_everything(demo_dir):
    for name in ("result.npz", "result.glb", "chamfer.png", "render.gif", "viewer.html", "input/ground_truth.npz"):
        f = demo_dir / name
        assert f.is_file() and f.stat().st_size > 100, name
    assert (demo_dir / "result.glb").read_bytes()[:4] == b"glTF"
    plys = sorted((demo_dir / "meshes").glob("*.ply"))
    assert len(plys) == 46  # 1.5 s at 30 fps, both ends
    with np.load(demo_dir / "result.npz") as d:
        s = json.loads(str(d["settings"]))
        assert s["iters"] == 4 and s["refine_iters"] == 4
        assert d["rotations"].shape == (46, 31, 3, 3)
    # a demo never overwrites without --force
    r = _cli("demo", "--out", demo_dir, "--duration", "1.5", "--iters", "1", "--refine-iters", "0")
    assert r.returncode != 0 and "--force" in r.stderr


@pytest.mark.slow
def test_render_mp4(demo_dir, tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "r.mp4"
    r = _cli("render", demo_dir / "result.npz", "--out", out, "--points", demo_dir / "input")
    assert r.returncode == 0, r.stderr[-2000:]
    data = out.read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 2000
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(out))
    meta = reader.__next__()
    frames = list(reader)
    assert len(frames) == 46 and meta["fps"] == pytest.approx(30.0)
    bad = _cli("render", demo_dir / "result.npz", "--out", tmp_path / "r.avi")
    assert bad.returncode != 0 and ".mp4 or .gif" in bad.stderr


def test_live_viewer_scene(anny_decimated, sliding_body):
    """The viser scene holds the body and points, the timeline moves them, the web client is served."""
    pytest.importorskip("viser")
    from primocap.viz.live import LiveViewer, points_for_frames

    T = 6
    V = sliding_body(T, 0.5)
    times = np.arange(T) / 30
    pts = [V[k][::7] for k in range(0, T, 2)]
    v = LiveViewer(times, V, anny_decimated.faces().numpy(), pts, times[::2], port=_free_port(), fps=10)
    try:
        html = urllib.request.urlopen(f"http://127.0.0.1:{v.port}/", timeout=10).read()
        assert b"<html" in html.lower()
        v.slider.value = 4  # as a user scrubbing the timeline
        assert v.frame == 4
        np.testing.assert_allclose(v.mesh.vertices, V[4])
        np.testing.assert_allclose(v.cloud.points, pts[2], atol=2e-3)  # sent as float16
        v.slider.value = 3  # no input frame at t = 0.1 s: no points drawn
        assert len(v.cloud.points) == 0 and v.clock.value == f"{times[3]:.3f}"
        v.playing.value = True
        v.step()
        assert v.frame == 4
        v.slider.value = T - 1
        v.step()
        assert v.frame == 0  # wraps around
        v.playing.value = False
        v.step()
        assert v.frame == 0
    finally:
        v.close()
    assert points_for_frames(times, None, None) == [None] * T
    assert points_for_frames(times, times[::2], pts) == [0, None, 1, None, 2, None]


@pytest.mark.slow
def test_view_cli_serves_and_stops(demo_dir):
    pytest.importorskip("viser")
    port = _free_port()
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "primocap.cli",
            "view",
            str(demo_dir / "result.npz"),
            "--points",
            str(demo_dir / "input"),
            "--port",
            str(port),
            "--max-seconds",
            "20",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    try:
        deadline, html = time.time() + 90, None
        while time.time() < deadline and html is None and p.poll() is None:
            try:
                html = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).read()
            except OSError:
                time.sleep(0.5)
        assert html is not None and b"<html" in html.lower(), p.stderr.read() if p.poll() is not None else "no server"
    finally:
        p.terminate()
        p.wait(timeout=30)
    r = _cli("view", demo_dir / "result.npz", "--port", "0")
    assert r.returncode != 0 and "--port" in r.stderr

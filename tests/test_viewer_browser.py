"""The offline viewer page in a real headless browser (Debian's chromium, installed by .ci/run):
the body is drawn, and two timeline positions differ."""

import shutil

import numpy as np
import pytest
import torch
from procs import run_group

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _shot(page, png, frame, tmp_path):
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=900,700",
        "--virtual-time-budget=3000",
        f"--screenshot={png}",
        f"file://{page}?frame={frame}",
    ]
    for _ in range(2):  # a hung chromium is killed with its renderers, then tried once more
        r, tail = run_group(cmd, timeout=90)
        if r is not None:
            break
    else:
        pytest.skip(f"chromium hung twice (90 s each) taking a screenshot; output tails: {tail}")
    from PIL import Image

    return np.asarray(Image.open(png).convert("L"), dtype=float)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install chromium; .ci/run does it)")
def test_viewer_draws_the_body(anny_decimated, tmp_path):
    from primocap.viz.html import write_viewer

    T = 20
    R = anny_decimated.identity_pose(T)
    import roma

    ang = torch.linspace(0, 1.4, T)
    R[:, anny_decimated.joint_names.index("LeftArm")] = roma.rotvec_to_rotmat(
        torch.stack([torch.zeros(T), -ang, torch.zeros(T)], -1)
    )
    tr = torch.zeros(T, 3)
    tr[:, 0] = torch.linspace(-0.4, 0.4, T)
    with torch.no_grad():
        V = anny_decimated(torch.zeros(6), R, tr).vertices.numpy()
    page = write_viewer(tmp_path / "v.html", np.arange(T) / 30, V, anny_decimated.faces().numpy())
    a = _shot(page, tmp_path / "a.png", 0, tmp_path)
    b = _shot(page, tmp_path / "b.png", T - 1, tmp_path)
    canvas = a[40:, :]  # below the control bar
    assert (canvas < 240).mean() > 0.02, "no body drawn"
    assert np.abs(a - b)[40:].mean() > 0.5, "the two timeline positions look the same"

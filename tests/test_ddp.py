"""The training command runs under torchrun with 2 CPU processes (gloo)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_torchrun_two_processes(sample_cache, tmp_path):
    """On the cache of the shipped sample clip (``conftest.sample_cache``)."""
    if shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists():
        pytest.skip("torchrun not on PATH")
    cache = sample_cache
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = tmp_path / "run"
    cmd = [
        torchrun,
        "--nproc_per_node",
        "2",
        "--standalone",  # rendezvous on a free port: no clash with another run on the machine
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
        "--steps",
        "4",
        "--batch-size",
        "2",
        "--frames",
        "8",
        "--vertex-frames",
        "4",
        "--log-every",
        "2",
        "--ckpt-every",
        "2",
        "--val-every",
        "100",
    ]
    try:
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired as e:  # fail with what the ranks printed, not a bare timeout
        tail = (e.stderr or b"")[-3000:]
        pytest.fail(f"torchrun did not finish in 240 s; stderr tail:\n{tail!r}")
    assert r.returncode == 0, r.stderr[-2000:]
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4]
    assert json.loads((out / "state.json").read_text())["step"] == 4
    assert (out / "last.safetensors").exists()

"""The training command runs under torchrun with 2 CPU processes (gloo)."""

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
from procs import run_group


@pytest.mark.slow
def test_torchrun_two_processes(sample_cache, tmp_path):
    """On the cache of the shipped sample clip (``conftest.sample_cache``)."""
    if shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists():
        pytest.skip("torchrun not on PATH")
    cache = sample_cache
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    env = dict(os.environ, OMP_NUM_THREADS="1")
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
        "OUT",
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
    # gloo on the loopback device: no dependence on how the host name resolves. A run that hangs
    # (seen once in CI, before any rank printed) is killed with its ranks and tried once more, in
    # a fresh folder; a second hang fails with what both tries printed.
    env["GLOO_SOCKET_IFNAME"] = "lo"
    tails = []
    for attempt in range(2):
        out = tmp_path / f"run{attempt}"
        r, tail = run_group([str(out) if c == "OUT" else c for c in cmd], timeout=150, env=env)
        if r is not None:
            break
        tails.append(tail)
    else:
        pytest.fail(f"torchrun hung twice (150 s each); output tails: {tails!r}")
    assert r.returncode == 0, r.stderr[-2000:]
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4]
    assert json.loads((out / "state.json").read_text())["step"] == 4
    assert (out / "last.safetensors").exists()

"""The whole pipeline on a body other than Anny (the tiny synthetic body, as a user's SMPL file
would be): data prepare, train prior, evaluate prior, train mapping, synth, capture, evaluate,
export and render, each with --body, and the refusals when the body does not match."""

from __future__ import annotations

import json

import numpy as np
import pytest

from primocap.cli import main
from primocap.errors import PrimocapError
from primocap.model.shipped import ASSETS

SAMPLE = ASSETS / "samples" / "01_03.bvh"
TINY = ["--preset", "tiny", "--batch-size", "2", "--frames", "16", "--log-every", "1", "--ckpt-every", "1"]
COMMON = ["--steps", "2", "--warmup-steps", "1", "--threads", "1", "--no-bf16"]


def _refused(argv: list[str], capsys, match: str) -> None:
    capsys.readouterr()
    assert main(argv) != 0
    assert match in capsys.readouterr().err


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(root, cache, prior, encoder) trained two steps each on the synthetic body."""
    root = tmp_path_factory.mktemp("other-body")
    body = ["--body", "synthetic"]
    assert main(["data", "prepare", str(SAMPLE), "--out", str(root / "cache"), "--workers", "1", *body]) == 0
    assert json.loads((root / "cache" / "meta.json").read_text())["body_model"] == "synthetic-tiny"
    assert (
        main(["train", "prior", "--data", str(root / "cache"), "--out", str(root / "prior"), *TINY, *COMMON, *body])
        == 0
    )
    prior = root / "prior" / "last.safetensors"
    args = ["--prior", str(prior), "--data", str(root / "cache"), "--out", str(root / "enc"), *COMMON, *body]
    assert (
        main(["train", "mapping", *args, "--batch-size", "2", "--max-frames", "8", "--points-range", "16", "32"]) == 0
    )
    return root, root / "cache", prior, root / "enc" / "last.safetensors"


def test_training_refuses_a_cache_of_another_body(trained, sample_cache, tmp_path, capsys):
    root, cache, prior, _ = trained
    body = ["--body", "synthetic"]  # an Anny cache, the synthetic body
    _refused(
        ["train", "prior", "--data", str(sample_cache), "--out", str(tmp_path / "p"), *TINY, *COMMON, *body],
        capsys,
        "cache is for body",
    )
    argv = [
        "train",
        "mapping",
        "--prior",
        str(prior),
        "--data",
        str(sample_cache),
        "--out",
        str(tmp_path / "e"),
        *COMMON,
        *body,
    ]
    _refused(argv, capsys, "cache is for body")


def test_evaluate_prior_on_the_synthetic_body(trained, tmp_path, capsys):
    _, _, prior, _ = trained
    argv = [
        "evaluate",
        "prior",
        "--checkpoint",
        str(prior),
        "--motions",
        str(SAMPLE),
        "--durations",
        "1",
        "--max-windows",
        "1",
        "--json",
    ]
    assert main([*argv, "--body", "synthetic"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.isfinite(res["mpjpe_mm"]).all()
    assert main([*argv, "--body", "synthetic", "--fit-steps", "20"]) == 0  # the codes fitted: nearer
    fitted = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert fitted["mpjpe_mm"][0] < res["mpjpe_mm"][0]
    _refused([*argv, "--body", "synthetic", "--fit-steps", "-1"], capsys, "fit steps must be >= 0")
    _refused(argv, capsys, "synthetic-tiny")  # the prior is not on Anny
    _refused(["evaluate", "prior", "--motions", str(SAMPLE), "--body", "synthetic"], capsys, "shipped prior is on Anny")
    png = tmp_path / "fig4.png"
    png.write_bytes(b"mine")
    _refused([*argv, "--body", "synthetic", "--plot", str(png)], capsys, "--force")
    assert png.read_bytes() == b"mine"
    assert main([*argv, "--body", "synthetic", "--plot", str(png), "--force"]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_capture_evaluate_export_on_the_synthetic_body(trained, tmp_path, capsys):
    _, _, prior, enc = trained
    body = ["--body", "synthetic"]
    clouds = tmp_path / "clouds"
    synth = ["synth", str(SAMPLE), "--out", str(clouds), "--points", "200", "--fps", "5", "--duration", "1.0", *body]
    assert main(synth) == 0
    out = tmp_path / "res.npz"
    cap = ["capture", str(clouds), "--out", str(out), "--checkpoint", str(prior), "--encoder", str(enc)]
    cap += ["--iters", "2", "--refine-iters", "2", "--no-crop", "--json"]
    _refused(["capture", str(clouds), "--out", str(out), *body], capsys, "shipped models are on Anny")
    _refused(cap, capsys, "synthetic-tiny")  # models trained on the synthetic body, loaded for Anny
    assert main([*cap, *body]) == 0
    with np.load(out) as r:
        assert str(r["body_model"]) == "synthetic-tiny" and np.isfinite(r["rotations"]).all()
    capsys.readouterr()
    assert main(["evaluate", str(out), "--gt", str(clouds / "ground_truth.npz"), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert np.isfinite(metrics["chamfer_mm"]) and metrics["vertex_error_mm"] is not None
    assert main(["export", str(out), "--out", str(tmp_path / "res.bvh"), "--format", "bvh"]) == 0
    assert (tmp_path / "res.bvh").read_text().startswith("HIERARCHY")
    argv = [
        "export",
        str(out),
        "--out",
        str(tmp_path / "x.bvh"),
        "--format",
        "bvh",
        "--body",
        "smplh",
        "--body-path",
        "x",
    ]
    _refused(argv, capsys, "x")  # no such model file


def test_a_result_names_its_body():
    from primocap.body.registry import BodyArgs
    from primocap.evaluate.evaluate import body_for_id

    with pytest.raises(PrimocapError, match="--body-path"):  # an SMPL-family result needs the file
        body_for_id("smplh-neutral")
    with pytest.raises(PrimocapError, match="--body gives 'synthetic-tiny'"):
        body_for_id("anny-cmu_mb", "decimated", BodyArgs("synthetic"))
    assert body_for_id("synthetic-tiny", "decimated", BodyArgs("synthetic")).body_id == "synthetic-tiny"

"""Robustness of the command line: bad inputs are refused with one clear line, never a traceback.

Every CLI command validates what it is given and exits with status 2 and ONE line on stderr
(``primocap COMMAND: error: FILE: what is wrong``) naming the file, the frame or line, and the
problem; it leaves no partial output (the output path does not exist afterwards and no
``.NAME.*.tmp`` temporary remains beside it). ``--debug`` shows the traceback instead.

A representative case of each kind runs as a real subprocess (``python -m primocap.cli``: exit
status and the whole of stderr are checked; about 3 s each, for the imports); the many cheap
variations of capture's input validation and of checkpoint loading run in-process through
:func:`primocap.cli.main` (it returns the exit status; an exception escaping it is a traceback).
The readers are fuzzed with hypothesis (deterministic, 100 examples; set
``PRIMOCAP_FUZZ_EXAMPLES=N`` for a longer, randomised campaign).

Several tests are regressions for bugs this suite found (their names say which case).
"""

from __future__ import annotations

import functools
import io
import json
import os
import struct
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from bvh_samples import THREE_JOINT_BVH
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from primocap.cli import main
from primocap.data.motion import Motion
from primocap.errors import PrimocapError
from primocap.io.pointclouds import read_sequence

SAMPLE_BVH = Path(__file__).resolve().parents[1] / "src" / "primocap" / "assets" / "samples" / "01_03.bvh"
#: printed by NVIDIA warp's native library (imported by Anny) on machines without a CUDA driver
ENV_NOISE = ("Warp CUDA warning",)


# ============================================================================ helpers
def run_cli(*args, timeout=120) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, "-m", "primocap.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )


_CLI_CACHE: dict[str, subprocess.CompletedProcess] = {}


def run_cli_once(key: str, *args) -> subprocess.CompletedProcess:
    """:func:`run_cli`, run once per module for ``key`` (several tests check one run)."""
    if key not in _CLI_CACHE:
        _CLI_CACHE[key] = run_cli(*args)
    return _CLI_CACHE[key]


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(ENV_NOISE)]


def assert_no_output(out: Path) -> None:
    out = Path(out)
    assert not out.exists(), f"partial output left behind: {out}"
    if out.parent.is_dir():
        stray = sorted(p.name for p in out.parent.glob(".*.tmp"))
        assert not stray, f"temporary files left in {out.parent}: {stray}"


def assert_refused(rc: int, stderr: str, command: str, fragments=(), out: Path | None = None) -> str:
    """Exit status 2, exactly one stderr line ``primocap COMMAND: error: ...`` holding every
    fragment, no traceback, and (if ``out``) no output nor temporary. Returns the line."""
    assert "Traceback" not in stderr, stderr
    lines = error_lines(stderr)
    assert rc == 2, (rc, stderr)
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{stderr}"
    line = lines[0]
    assert line.startswith(f"primocap {command}: error: "), line
    for frag in fragments:
        assert str(frag) in line, f"{frag!r} not in {line!r}"
    if out is not None:
        assert_no_output(out)
    return line


def assert_cli_refused(r: subprocess.CompletedProcess, command: str, fragments=(), out: Path | None = None) -> str:
    return assert_refused(r.returncode, r.stderr, command, fragments, out)


def run_main(capsys, *args) -> tuple[int, str]:
    """``primocap ARGS`` in-process -> (exit status, stderr)."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


# ============================================================================ inputs
_RNG = np.random.default_rng(0)


def person_cloud(n: int = 200, scale: float = 1.0) -> np.ndarray:
    """``n`` points in a person-sized box (0.6 x 1.7 x 0.3 m), times ``scale``."""
    p = _RNG.uniform([-0.3, 0.0, -0.15], [0.3, 1.7, 0.15], (n, 3))
    return (p * scale).astype(np.float32)


def write_seq_npz(path: Path, frames, timestamps, **override) -> Path:
    arrays = {
        "points": np.concatenate(frames),
        "lengths": np.array([len(f) for f in frames], np.int64),
        "timestamps": np.asarray(timestamps, np.float64),
    }
    arrays.update(override)
    np.savez(path, **arrays)
    return path


def ascii_ply(rows: list[str], count: int | None = None) -> str:
    n = len(rows) if count is None else count
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    return head + "".join(r + "\n" for r in rows)


def bvh_lines() -> tuple[list[str], list[str]]:
    """(hierarchy lines up to and including ``MOTION``, the data lines) of the shipped clip."""
    lines = SAMPLE_BVH.read_text().splitlines()
    m = lines.index("MOTION")
    return lines[: m + 1], lines[m + 3 :]


def write_bvh(path: Path, declared: int, data: list[str]) -> Path:
    head, _ = bvh_lines()
    path.write_text("\n".join([*head, f"Frames: {declared}", "Frame Time: .0083333", *data]) + "\n")
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> SimpleNamespace:
    """Bad (and a few good) inputs shared by the tests of this module."""
    d = tmp_path_factory.mktemp("inputs")
    f = SimpleNamespace(dir=d)
    f.good_seq = write_seq_npz(d / "good.npz", [person_cloud() for _ in range(5)], np.arange(5) / 10)
    _, data = bvh_lines()
    f.short_bvh = write_bvh(d / "short.bvh", 20, data[:20])  # a valid 20-frame clip
    f.truncated_bvh = write_bvh(d / "truncated.bvh", 20, data[:10])  # declares 20, holds 10
    bad = list(data[:10])
    bad[4] = " ".join(bad[4].split()[:-2])  # frame 5 lacks 2 of its 96 values
    f.bad_line_bvh = write_bvh(d / "badline.bvh", 10, bad)
    f.bad_line_no = len(bvh_lines()[0]) + 2 + 5  # hierarchy + Frames + Frame Time, then frame 5
    f.three_joint_bvh = d / "three.bvh"
    f.three_joint_bvh.write_text(THREE_JOINT_BVH)
    f.a_file = d / "a_file.txt"
    f.a_file.write_text("not a folder\n")
    return f


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory, anny_decimated) -> SimpleNamespace:
    """Checkpoints primocap must refuse: text, safetensors without metadata, another body model,
    truncated."""
    import torch
    from safetensors.torch import save_file

    from primocap.model.checkpoint import prior_meta, save_checkpoint
    from primocap.model.config import Normalisation, preset
    from primocap.model.prior import MotionPrior

    d = tmp_path_factory.mktemp("checkpoints")
    c = SimpleNamespace()
    c.text = d / "notes.safetensors"
    c.text.write_text("this is not a checkpoint\n")
    c.no_meta = d / "plain.safetensors"
    save_file({"w": torch.zeros(3)}, str(c.no_meta))
    torch.manual_seed(0)
    model = MotionPrior(preset("tiny", num_joints=21, shape_dim=6))
    smpl = SimpleNamespace(
        body_id="smpl-neutral", joint_names=anny_decimated.joint_names, modelled_indices=anny_decimated.modelled_indices
    )
    c.other_body = save_checkpoint(
        d / "smpl_prior.safetensors", model, prior_meta(model.cfg, Normalisation(), smpl, "test", 0)
    )
    good = save_checkpoint(
        d / "anny_prior.safetensors", model, prior_meta(model.cfg, Normalisation(), anny_decimated, "test", 0)
    )
    c.truncated = d / "truncated.safetensors"
    raw = good.read_bytes()
    c.truncated.write_bytes(raw[: len(raw) // 2])
    c.missing = d / "missing.safetensors"
    return c


# ============================================================================ capture: in-process
def _folder(d: Path, frames: dict[str, str | bytes], index: str | None = "timestamps") -> Path:
    d.mkdir()
    for name, content in frames.items():
        (d / name).write_bytes(content.encode() if isinstance(content, str) else content)
    if index == "timestamps":
        (d / "timestamps.txt").write_text("".join(f"{i / 10}\n" for i in range(len(frames))))
    return d


def _binary_ply(points: np.ndarray) -> bytes:
    from primocap.io.ply import ply_bytes

    return ply_bytes(points, None, binary=True)


GOOD_XYZ = "0 0 0\n0.3 1.7 0.2\n0.1 0.9 0.1\n"


def _case_missing(d):
    return d / "does-not-exist", [], ["does-not-exist", "does not exist"]


def _case_empty_folder(d):
    (d / "empty").mkdir()
    return d / "empty", [], ["empty", "no frame files"]


def _case_zero_points_ply(d):
    p = _folder(d / "zero_ply", {"f0.ply": ascii_ply([]), "f1.ply": ascii_ply(GOOD_XYZ.strip().splitlines())})
    return p, [], ["frame 0 (f0.ply)", "no points"]


def _case_zero_points_xyz(d):
    p = _folder(d / "zero_xyz", {"a.xyz": "", "b.xyz": GOOD_XYZ}, index=None)
    return p, ["--input-fps", "10"], ["frame 0 (a.xyz)", "no points"]


def _case_no_timestamps(d):
    p = _folder(d / "no_index", {"a.xyz": GOOD_XYZ, "b.xyz": GOOD_XYZ}, index=None)
    return p, [], ["no_index", "no timestamps", "--input-fps"]


def _case_timestamps_count(d):
    p = _folder(d / "ts_count", {"a.xyz": GOOD_XYZ, "b.xyz": GOOD_XYZ}, index=None)
    (p / "timestamps.txt").write_text("0.0\n")
    return p, [], ["timestamps.txt", "1 timestamps", "2 frame files"]


def _case_nan(d):
    fr = [person_cloud() for _ in range(5)]
    fr[2][7, 1] = np.nan
    return write_seq_npz(d / "nan.npz", fr, np.arange(5) / 10), [], ["nan.npz", "frame 2", "NaN"]


def _case_millimetres(d):
    p = write_seq_npz(d / "mm.npz", [person_cloud(scale=1000) for _ in range(5)], np.arange(5) / 10)
    return p, [], ["mm.npz", "millimetres", "--units mm"]


def _case_single_frame(d):
    return write_seq_npz(d / "single.npz", [person_cloud()], [0.0]), [], ["single.npz", "single frame"]


def _case_unsorted(d):
    p = write_seq_npz(d / "unsorted.npz", [person_cloud() for _ in range(4)], [0.0, 0.2, 0.1, 0.3])
    return p, [], ["unsorted.npz", "frame 2", "frame 1", "not increasing"]


def _case_duplicate(d):
    p = write_seq_npz(d / "dup.npz", [person_cloud() for _ in range(4)], [0.0, 0.1, 0.1, 0.3])
    return p, [], ["dup.npz", "frame 1 and frame 2", "same timestamp"]


def _case_negative(d):
    p = write_seq_npz(d / "neg.npz", [person_cloud() for _ in range(4)], [-0.1, 0.0, 0.1, 0.3])
    return p, [], ["neg.npz", "frame 0", "negative"]


def _case_lengths_points(d):
    fr = [person_cloud() for _ in range(4)]
    p = write_seq_npz(d / "lengths.npz", fr, np.arange(4) / 10, lengths=np.array([200, 200, 200, 199]))
    return p, [], ["lengths.npz", "'lengths' sums to 799", "800 rows"]


def _case_lengths_timestamps(d):
    p = write_seq_npz(d / "frames.npz", [person_cloud() for _ in range(4)], np.arange(3) / 10)
    return p, [], ["frames.npz", "'timestamps' has 3 entries", "4 frames"]


def _case_truncated_ply(d):
    raw = _binary_ply(person_cloud())
    p = _folder(d / "trunc_ply", {"a.ply": _binary_ply(person_cloud()), "b.ply": raw[: len(raw) // 2]})
    return p, [], ["b.ply", "truncated", "200 vertices"]


def _case_corrupt_ascii_ply(d):
    p = _folder(d / "bad_ply", {"a.ply": ascii_ply(["0 0 zz", "1 1 1"]), "b.ply": ascii_ply(["0 0 0", "1 1 1"])})
    return p, [], ["a.ply", "line 8", "'zz'"]


def _case_garbage_ply(d):
    p = _folder(d / "garbage_ply", {"a.ply": b"\x00\xff garbage \x89PNG", "b.ply": _binary_ply(person_cloud())})
    return p, [], ["a.ply", "not a PLY file"]


def _case_truncated_npz(d):
    src = write_seq_npz(d / "whole.npz", [person_cloud() for _ in range(5)], np.arange(5) / 10)
    raw = src.read_bytes()
    p = d / "half.npz"
    p.write_bytes(raw[: len(raw) // 2])
    return p, [], ["half.npz", "corrupt"]


def _case_fps_zero(d):
    return (
        write_seq_npz(d / "ok1.npz", [person_cloud() for _ in range(5)], np.arange(5) / 10),
        ["--fps", "0"],
        ["--fps", "positive"],
    )


def _case_iters_negative(d):
    return (
        write_seq_npz(d / "ok2.npz", [person_cloud() for _ in range(5)], np.arange(5) / 10),
        ["--iters", "-1"],
        ["--iters", ">= 0", "-1"],
    )


def _case_points_weight_one(d):
    return (
        write_seq_npz(d / "ok4.npz", [person_cloud() for _ in range(5)], np.arange(5) / 10),
        ["--points-weight", "1"],
        ["points_weight", "(0, 1)"],
    )


def _case_units_unknown(d):
    return (
        write_seq_npz(d / "ok3.npz", [person_cloud() for _ in range(5)], np.arange(5) / 10),
        ["--units", "km"],
        ["'km'", "units"],
    )


CAPTURE_CASES = {name[len("_case_") :]: fn for name, fn in dict(globals()).items() if name.startswith("_case_")}


@pytest.mark.parametrize("case", sorted(CAPTURE_CASES))
def test_capture_refuses_bad_input(case, tmp_path, capsys):
    inp, extra, fragments = CAPTURE_CASES[case](tmp_path)
    out = tmp_path / "result.npz"
    rc, err = run_main(capsys, "capture", inp, "--out", out, *extra)
    assert_refused(rc, err, "capture", fragments, out)


def test_capture_refuses_to_overwrite(files, tmp_path, capsys):
    out = tmp_path / "result.npz"
    out.write_bytes(b"precious")
    rc, err = run_main(capsys, "capture", files.good_seq, "--out", out)
    assert_refused(rc, err, "capture", [str(out), "exists", "--force"])
    assert out.read_bytes() == b"precious"
    assert not list(tmp_path.glob(".*.tmp"))


# ============================================================================ capture: subprocesses
def test_cli_capture_missing_input(tmp_path):
    out = tmp_path / "r.npz"
    r = run_cli("capture", tmp_path / "nowhere", "--out", out)
    assert_cli_refused(r, "capture", [tmp_path / "nowhere", "does not exist"], out)


def test_cli_capture_millimetres_as_metres(tmp_path):
    inp = write_seq_npz(tmp_path / "mm.npz", [person_cloud(scale=1000) for _ in range(4)], np.arange(4) / 10)
    out = tmp_path / "r.npz"
    r = run_cli("capture", inp, "--out", out)
    line = assert_cli_refused(r, "capture", [inp, "--units mm"], out)
    assert "spans" in line  # says how big the cloud is


def test_cli_capture_existing_output_is_untouched(files, checkpoints, tmp_path):
    """Refused without --force; with --force, a run that fails (here: a checkpoint for another
    body model) still leaves the existing file as it was."""
    out = tmp_path / "r.npz"
    out.write_bytes(b"precious")
    r = run_cli("capture", files.good_seq, "--out", out)
    assert_cli_refused(r, "capture", [out, "--force"])
    r = run_cli("capture", files.good_seq, "--out", out, "--force", "--checkpoint", checkpoints.other_body)
    assert_cli_refused(r, "capture", [checkpoints.other_body, "smpl-neutral", "anny"])
    assert out.read_bytes() == b"precious"
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_debug_shows_traceback(tmp_path):
    out = tmp_path / "r.npz"
    r = run_cli("capture", tmp_path / "nowhere", "--out", out, "--debug")
    assert r.returncode != 0
    assert "Traceback" in r.stderr and "PrimocapError" in r.stderr and "does not exist" in r.stderr
    assert_no_output(out)


# ============================================================================ checkpoints
CKPT_CASES = {
    "text": ["not a readable safetensors checkpoint"],
    "no_meta": ["not a primocap checkpoint"],
    "other_body": ["smpl-neutral", "anny-cmu_mb"],
    "truncated": ["checkpoint"],
    "missing": ["not found"],
}


@pytest.mark.parametrize("case", sorted(CKPT_CASES))
def test_checkpoint_refused_in_process(case, checkpoints, files, tmp_path, capsys):
    ckpt = getattr(checkpoints, case)
    rc, err = run_main(capsys, "evaluate", "prior", "--checkpoint", ckpt)
    assert_refused(rc, err, "evaluate prior", [ckpt, *CKPT_CASES[case]])
    out = tmp_path / "r.npz"
    rc, err = run_main(capsys, "capture", files.good_seq, "--out", out, "--checkpoint", ckpt, "--iters", "0")
    assert_refused(rc, err, "capture", [ckpt, *CKPT_CASES[case]], out)


def test_cli_evaluate_prior_text_checkpoint(checkpoints):
    r = run_cli("evaluate", "prior", "--checkpoint", checkpoints.text)
    assert_cli_refused(r, "evaluate prior", [checkpoints.text, "safetensors"])


def test_cli_evaluate_prior_checkpoint_for_another_body(checkpoints):
    r = run_cli("evaluate", "prior", "--checkpoint", checkpoints.other_body)
    assert_cli_refused(r, "evaluate prior", [checkpoints.other_body, "body model", "smpl-neutral"])


def test_cli_capture_checkpoint_without_metadata(files, checkpoints, tmp_path):
    out = tmp_path / "r.npz"
    r = run_cli("capture", files.good_seq, "--out", out, "--checkpoint", checkpoints.no_meta)
    assert_cli_refused(r, "capture", [checkpoints.no_meta, "not a primocap checkpoint"], out)


# ============================================================================ BVH: synth / data import
def test_cli_data_import_truncated_bvh(files, tmp_path):
    out = tmp_path / "m.npz"
    r = run_cli("data", "import", files.truncated_bvh, "--out", out)
    assert_cli_refused(r, "data import", [files.truncated_bvh, "line ", "truncated", "10 frames", "20"], out)


def test_cli_synth_bvh_line_with_wrong_value_count(files, tmp_path):
    out = tmp_path / "seq"
    r = run_cli("synth", files.bad_line_bvh, "--out", out)
    assert_cli_refused(r, "synth", [files.bad_line_bvh, f"line {files.bad_line_no}", "frame 5", "96", "94"], out)


def _unknown_skeleton_run(files, tmp_path_factory):
    out = tmp_path_factory.mktemp("unknown") / "m.npz"
    return out, run_cli_once("unknown-skeleton", "data", "import", files.three_joint_bvh, "--out", out)


def test_cli_unknown_skeleton_lists_joints_and_maps(files, tmp_path_factory):
    out, r = _unknown_skeleton_run(files, tmp_path_factory)
    line = assert_cli_refused(r, "data import", ["Base, Middle, Tip", "--joint-map"], out)
    for builtin in ("cmu", "bandai", "mixamo"):
        assert builtin in line


def test_cli_unknown_skeleton_names_the_file(files, tmp_path_factory):
    out, r = _unknown_skeleton_run(files, tmp_path_factory)
    assert_cli_refused(r, "data import", [files.three_joint_bvh], out)


# ============================================================================ body models
def test_body_args_messages():
    """The body loader's messages (what the CLI prints once its flags parse)."""
    from primocap.body.registry import BodyArgs

    with pytest.raises(PrimocapError, match="--body-path"):
        BodyArgs(body="smpl").load_body("decimated")
    with pytest.raises(PrimocapError) as e:
        BodyArgs(body="smpl", body_path=Path("/nonexistent.npz")).load_body("decimated")
    assert "/nonexistent.npz" in str(e.value) and "not found" in str(e.value)


def test_cli_smpl_without_body_path(files, tmp_path):
    out = tmp_path / "m.npz"
    r = run_cli("data", "import", files.short_bvh, "--out", out, "--body", "smpl")
    assert_cli_refused(r, "data import", ["--body-path"], out)


def test_cli_smpl_body_path_missing(files, tmp_path):
    out = tmp_path / "seq"
    r = run_cli("synth", files.short_bvh, "--out", out, "--body", "smpl", "--body-path", "/nonexistent.npz")
    assert_cli_refused(r, "synth", ["/nonexistent.npz", "not found"], out)


# ============================================================================ other commands
def test_cli_output_below_a_file(files):
    out = files.a_file / "m.npz"
    r = run_cli("data", "import", files.short_bvh, "--out", out)
    assert_cli_refused(r, "data import", [files.a_file])


@pytest.mark.parametrize("records", ['{"method": "primocap"}\nnot json\n', '{"a": 1}\n'], ids=["not-json", "no-keys"])
def test_benchmark_merge_bad_records(records, tmp_path, capsys):
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "records.jsonl").write_text(records)
    out = tmp_path / "merged"
    rc, err = run_main(capsys, "benchmark", "merge", shard, "--out", out)
    assert_refused(rc, err, "benchmark merge", ["records.jsonl"], out)


def _motion_npz(path: Path, body_model="anny-cmu_mb", joints=2, **override) -> Path:
    arrays = {
        "timestamps": np.arange(3.0) / 10,
        "rotations": np.tile(np.eye(3, dtype=np.float32), (3, joints, 1, 1)),
        "trans": np.zeros((3, 3), np.float32),
        "shape": np.zeros(6, np.float32),
        "body_model": np.array(body_model),
        "joint_names": np.array([f"j{i}" for i in range(joints)]),
    }
    arrays.update(override)
    np.savez(path, **arrays)
    return path


def test_data_import_motion_on_another_body(tmp_path, capsys):
    src = _motion_npz(tmp_path / "smpl_motion.npz", body_model="smpl-neutral", joints=24)
    out = tmp_path / "m.npz"
    rc, err = run_main(capsys, "data", "import", src, "--out", out)
    assert_refused(rc, err, "data import", [src, "smpl-neutral"], out)


def test_result_commands_refuse_bad_files(tmp_path, capsys):
    """evaluate / export / view / render on a missing, truncated or foreign npz."""
    whole = _motion_npz(tmp_path / "whole.npz")
    half = tmp_path / "half.npz"
    half.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    cases = {tmp_path / "missing.npz": "not found", half: "not a readable .npz", foreign: "missing"}
    for src, frag in cases.items():
        for cmd, flag, out in (
            ("evaluate", "--gt", src),
            ("export", "--out", tmp_path / "e.glb"),
            ("view", "--html", tmp_path / "v.html"),
            ("render", "--out", tmp_path / "r.gif"),
        ):
            rc, err = run_main(capsys, cmd, src, flag, out)
            assert_refused(rc, err, cmd, [src, frag], None if cmd == "evaluate" else out)


# ============================================================================ atomic outputs
def _failing_savez(exc):
    def savez(file, *args, **kwds):
        file.write(b"PK\x03\x04 half an archive")  # something reached the disk
        raise exc

    return savez


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()], ids=["enospc", "ctrl-c"])
def test_save_npz_atomic_failure_leaves_nothing(exc, tmp_path, monkeypatch):
    from primocap.io.atomic import save_npz_atomic

    monkeypatch.setattr(np, "savez_compressed", _failing_savez(exc))
    target = tmp_path / "out" / "result.npz"
    with pytest.raises(type(exc)):
        save_npz_atomic(target, a=np.zeros(3))
    assert not target.exists()
    assert sorted(p.name for p in target.parent.iterdir()) == []  # no temporary folder either
    # an existing file (force=True) is left as it was
    target.write_bytes(b"previous")
    with pytest.raises(type(exc)):
        save_npz_atomic(target, force=True, a=np.zeros(3))
    assert target.read_bytes() == b"previous"
    assert sorted(p.name for p in target.parent.iterdir()) == ["result.npz"]


def test_write_sequence_folder_failure_leaves_nothing(tmp_path, monkeypatch):
    import primocap.io.pointclouds as pc

    seq = pc.sequence_from_arrays([person_cloud(50) for _ in range(3)], [0.0, 0.1, 0.2])
    calls = []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return b"ply\n"

    monkeypatch.setattr(pc, "ply_bytes", flaky)
    out = tmp_path / "seq"
    with pytest.raises(OSError):
        pc.write_sequence(out, seq, format="ply")
    assert not out.exists() and list(tmp_path.iterdir()) == []


# ============================================================================ fuzzing
FUZZ_EXAMPLES = int(os.environ.get("PRIMOCAP_FUZZ_EXAMPLES", "100"))
FUZZ = settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    derandomize="PRIMOCAP_FUZZ_EXAMPLES" not in os.environ,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _npz_bytes(compressed: bool, **arrays) -> bytes:
    b = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(b, **arrays)
    return b.getvalue()


def _seq_arrays():
    fr = [
        np.random.default_rng(k).uniform([-0.3, 0, -0.15], [0.3, 1.7, 0.15], (8, 3)).astype(np.float32)
        for k in range(3)
    ]
    return {"points": np.concatenate(fr), "lengths": np.array([8, 8, 8]), "timestamps": np.array([0.0, 0.1, 0.2])}


def _motion_arrays():
    return {
        "timestamps": np.arange(3.0) / 10,
        "rotations": np.tile(np.eye(3, dtype=np.float32), (3, 2, 1, 1)),
        "trans": np.zeros((3, 3), np.float32),
        "shape": np.zeros(6, np.float32),
        "body_model": np.array("anny-cmu_mb"),
        "joint_names": np.array(["a", "b"]),
        "source": np.array("fuzz"),
        "licence": np.array("CC0"),
    }


SEQ_BASES = [_npz_bytes(c, **_seq_arrays()) for c in (False, True)]
MOTION_BASES = [_npz_bytes(c, **_motion_arrays()) for c in (False, True)]


@st.composite
def mutated(draw, bases):
    """A valid npz (stored or deflated) with 1-8 bit flips, byte sets, cuts, insertions, deletions."""
    b = bytearray(draw(st.sampled_from(bases)))
    for _ in range(draw(st.integers(1, 8))):
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        op = draw(st.sampled_from(["flip", "set", "cut", "insert", "delete"]))
        if op == "flip":
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            b[i] = draw(st.integers(0, 255))
        elif op == "cut":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            del b[i : i + draw(st.integers(1, 16))]
    return bytes(b)


_DTYPES = ["f4", "f8", "f2", "i4", "i8", "u1", "u8", "b1", "c8", "U3", "S2", "M8[s]", "m8[s]"]
_any_array = st.sampled_from(_DTYPES).flatmap(
    lambda dt: hnp.arrays(
        np.dtype(dt), st.one_of(st.just(()), hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=4))
    )
)


def _arrays_for(keys):
    """All of ``keys`` (mostly) or any subset, each an array of any dtype and shape."""
    return st.one_of(
        st.fixed_dictionaries({k: _any_array for k in keys}),
        st.fixed_dictionaries({}, optional={k: _any_array for k in keys}),
    )


@st.composite
def near_valid_sequences(draw):
    """Well-formed npz sequences with hostile values: empty frames, NaN/inf/huge coordinates,
    any timestamps, lengths off by a little."""
    T = draw(st.integers(0, 4))
    lengths = draw(st.lists(st.integers(0, 5), min_size=T, max_size=T))
    coords = st.floats(allow_nan=True, allow_infinity=True, width=32)
    points = draw(hnp.arrays(np.float32, (sum(lengths), 3), elements=coords))
    t = draw(hnp.arrays(np.float64, (T,), elements=st.floats(allow_nan=True, allow_infinity=True)))
    lengths = np.array(lengths, np.int64)
    if T and draw(st.booleans()):
        lengths[draw(st.integers(0, T - 1))] += draw(st.sampled_from([1, -1, 255, 2**31 - 1, -(2**40)]))
    dtype = draw(st.sampled_from(["i8", "u8", "i4", "u1"]))
    return {"points": points, "lengths": lengths.astype(dtype), "timestamps": t}  # the cast may wrap: fine


def _only_primocap_errors(fn, path: Path) -> None:
    try:
        fn(path)
    except PrimocapError:
        pass


_read_streamed = functools.partial(read_sequence, stream=True)


@pytest.mark.parametrize(
    "bases,reader",
    [(SEQ_BASES, read_sequence), (SEQ_BASES, _read_streamed), (MOTION_BASES, Motion.load)],
    ids=["read_sequence", "read_sequence_stream", "motion_load"],
)
def test_fuzz_npz_mutated_bytes(bases, reader, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz_npz_bytes") / "data.npz"

    @FUZZ
    @given(mutated(bases))
    def check(data):
        path.write_bytes(data)
        _only_primocap_errors(reader, path)

    check()


@pytest.mark.parametrize("reader", [read_sequence, _read_streamed], ids=["eager", "stream"])
def test_fuzz_read_sequence_arrays(reader, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz_seq_arrays") / "seq.npz"

    @FUZZ
    @given(st.one_of(_arrays_for(["points", "lengths", "timestamps"]), near_valid_sequences()))
    def check(arrays):
        np.savez(path, **arrays)
        with np.errstate(all="ignore"):
            _only_primocap_errors(reader, path)

    check()


MOTION_ARRAYS_BUG = (
    "bug: data/motion.py Motion.from_npz / Motion.__post_init__ do not check dtypes and shapes: "
    "a 0-d joint_names or timestamps raises TypeError, a string rotations/trans/shape/timestamps "
    "array raises ValueError (not PrimocapError)"
)


def test_fuzz_motion_load_arrays(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz_motion_arrays") / "motion.npz"
    keys = ["timestamps", "rotations", "trans", "shape", "body_model", "joint_names", "source", "licence"]

    @settings(FUZZ, phases=[Phase.explicit, Phase.generate])  # no shrinking: the bug is known
    @given(_arrays_for(keys))
    def check(arrays):
        np.savez(path, **arrays)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ComplexWarning etc. from the casts
            _only_primocap_errors(Motion.load, path)

    check()


def _patch_central_directory(data: bytes, offset: int, value: int) -> bytes:
    """Set a 2-byte field of every central-directory entry of a zip."""
    b = bytearray(data)
    i = b.find(b"PK\x01\x02")
    while i >= 0:
        struct.pack_into("<H", b, i + offset, value)
        i = b.find(b"PK\x01\x02", i + 4)
    return bytes(b)


_ZIP_BUG = (
    "bug: data/motion.py load_npz.__enter__ and _SafeNpz.__getitem__ catch (BadZipFile, zlib.error, "
    "OSError, ValueError, EOFError) only; zipfile also raises RuntimeError (encrypted member) and "
    "NotImplementedError (unknown compression method)"
)
#: (zip field offset in a central-directory entry, value): flags = encrypted, method = 99
ZIP_DAMAGE = {"encrypted-member": (8, 1), "unknown-compression": (10, 99)}
MOTION_REGRESSIONS = {
    "encrypted-member": (
        _ZIP_BUG,
        lambda p: p.write_bytes(_patch_central_directory(MOTION_BASES[0], *ZIP_DAMAGE["encrypted-member"])),
    ),
    "unknown-compression": (
        _ZIP_BUG,
        lambda p: p.write_bytes(_patch_central_directory(MOTION_BASES[0], *ZIP_DAMAGE["unknown-compression"])),
    ),
    "0-d-joint_names": (MOTION_ARRAYS_BUG, lambda p: _motion_npz(p, joint_names=np.array("a"))),
    "0-d-timestamps": (MOTION_ARRAYS_BUG, lambda p: _motion_npz(p, timestamps=np.array(0.0))),
    "text-rotations": (MOTION_ARRAYS_BUG, lambda p: _motion_npz(p, rotations=np.full((3, 2, 3, 3), "x"))),
}


@pytest.mark.parametrize("case", list(MOTION_REGRESSIONS))
def test_motion_load_regressions(case, tmp_path):
    path = tmp_path / "motion.npz"
    MOTION_REGRESSIONS[case][1](path)
    with pytest.raises(PrimocapError, match="motion.npz"):
        Motion.load(path)


@pytest.mark.parametrize("case", sorted(ZIP_DAMAGE))
def test_read_sequence_damaged_zip(case, tmp_path):
    path = tmp_path / "seq.npz"
    path.write_bytes(_patch_central_directory(SEQ_BASES[0], *ZIP_DAMAGE[case]))
    with pytest.raises(PrimocapError, match="seq.npz"):
        read_sequence(path)


def test_export_encrypted_npz_is_refused(tmp_path, capsys):
    src = tmp_path / "result.npz"
    src.write_bytes(_patch_central_directory(MOTION_BASES[0], 8, 1))
    out = tmp_path / "e.glb"
    rc, err = run_main(capsys, "export", src, "--out", out)
    assert_refused(rc, err, "export", [src], out)


@pytest.mark.parametrize(
    "flag, expect",
    [
        ([], (True, ["l_forearm", "r_forearm"])),
        (["--no-unfold"], (False, ["l_forearm", "r_forearm"])),
        (["--unfold-joints", "l_forearm"], (True, ["l_forearm"])),
    ],
)
def test_cli_capture_unfold_flag_reaches_the_settings(flag, expect, files, tmp_path, capsys):
    out = tmp_path / "r.npz"
    rc, err = run_main(capsys, "capture", files.good_seq, "--out", out, "--iters", "1", "--refine-iters", "1", *flag)
    assert rc == 0, err
    with np.load(out) as z:
        s = json.loads(str(z["settings"]))
    assert (s["unfold"], s["unfold_joints"]) == expect

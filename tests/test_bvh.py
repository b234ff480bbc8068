"""Tests for primocap.data.bvh: parsing, conventions, FK, error messages, real files, fuzzing."""

from __future__ import annotations

import time
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from primocap.data.bvh import Bvh, parse_bvh_text, read_bvh
from primocap.errors import PrimocapError

# Line numbers matter for the error tests: HIERARCHY is line 1, MOTION line 21, data 24-25.
BASE = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT Head
    {
      OFFSET 0 5 0
      CHANNELS 1 Yrotation
      End Site
      {
        OFFSET 0 2 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
1 2 3 10 20 30 40 50 60 70
0 0 0 90 0 0 0 0 0 0
"""


# ---------------------------------------------------------------- naive references
def rx(a):
    a = np.deg2rad(a)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    a = np.deg2rad(a)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    a = np.deg2rad(a)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def naive_fk(R_local, t_local, parents):
    """Recursive textbook FK for one frame."""
    J = len(parents)
    G, p = [None] * J, [None] * J

    def world(j):
        if G[j] is None:
            if parents[j] < 0:
                G[j], p[j] = R_local[j], t_local[j]
            else:
                Gp, pp = world(parents[j])
                G[j], p[j] = Gp @ R_local[j], pp + Gp @ t_local[j]
        return G[j], p[j]

    for j in range(J):
        world(j)
    return np.stack(G), np.stack(p)


def line_of(text: str, marker: str) -> int:
    for i, line in enumerate(text.split("\n"), 1):
        if marker in line:
            return i
    raise AssertionError(marker)


# ---------------------------------------------------------------- parsing
def test_parse_hand_written():
    b = parse_bvh_text(BASE, "hand.bvh")
    assert isinstance(b, Bvh)
    assert b.path == "hand.bvh"
    assert b.names == ["Hips", "Spine", "Head"]
    assert b.parents == [-1, 0, 1]
    np.testing.assert_array_equal(b.offsets, [[0, 0, 0], [0, 10, 0], [0, 5, 0]])
    assert b.offsets.dtype == np.float64
    assert b.channels == [
        ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"],
        ["Xrotation", "Yrotation", "Zrotation"],
        ["Yrotation"],
    ]
    assert list(b.end_sites) == [2]
    np.testing.assert_array_equal(b.end_sites[2], [0, 2, 0])
    assert b.frame_time == pytest.approx(0.04)
    assert b.fps == pytest.approx(25.0)
    assert b.num_frames == 2 and b.num_joints == 3
    assert b.motion.shape == (2, 10) and b.motion.dtype == np.float64
    np.testing.assert_allclose(b.timestamps, [0.0, 0.04])
    assert b.children(0) == [1] and b.children(1) == [2] and b.children(2) == []
    np.testing.assert_allclose(b.rest_positions(), [[0, 0, 0], [0, 10, 0], [0, 15, 0]])
    np.testing.assert_allclose(b.end_site_positions_rest()[2], [0, 17, 0])


def test_tolerant_tokenising():
    text = (
        "\ufeffhierarchy\r\n\r\n"
        "root mixamorig:Hips {\r\n"
        "\toffset\t0  0\t0\r\n"
        "\tchannels   3\tXPOSITION yposition Zposition\r\n"
        "\tJOINT Bip01.L-arm_2\r\n\t{\r\n"
        "\t\tOFFSET 1 0 0\r\n"
        "\t\tCHANNELS 2 Zrotation\r\n\t\t  Xrotation\r\n"  # channel list may wrap
        "\t\tend site\r\n\t\t{ OFFSET 0 1 0 }\r\n"
        "\t\tJOINT Child\r\n\t\t{\r\n\t\t\tOFFSET 0 0 1\r\n\t\t\tCHANNELS 0\r\n\t\t}\r\n"
        "\t}\r\n"
        "\tEnd Site\r\n\t{\r\n\t\tOFFSET 0 0 -1\r\n\t}\r\n"
        "}\r\n\r\n"
        "motion\r\n"
        "frames:\t2\r\n"
        "FRAME TIME:\t0.0083333\r\n"
        "\r\n"
        "1 2 3 4 5\r\n"
        "\t6\t7  8 9 10\r\n"
        "\r\n\r\n"
    )
    b = parse_bvh_text(text, "crlf.bvh")
    assert b.names == ["mixamorig:Hips", "Bip01.L-arm_2", "Child"]
    assert b.parents == [-1, 0, 1]
    assert b.channels == [["Xposition", "Yposition", "Zposition"], ["Zrotation", "Xrotation"], []]
    assert sorted(b.end_sites) == [0, 1]  # End Site under the root and on a joint with a child
    np.testing.assert_array_equal(b.end_sites[0], [0, 0, -1])
    np.testing.assert_array_equal(b.motion, [[1, 2, 3, 4, 5], [6, 7, 8, 9, 10]])
    assert b.frame_time == pytest.approx(0.0083333)
    G, p = b.forward_kinematics()
    np.testing.assert_allclose(p[0, 0], [1, 2, 3])


def test_read_bvh_file_and_max_frames(tmp_path):
    f = tmp_path / "x.bvh"
    f.write_text(BASE)
    b = read_bvh(f)
    assert b.path == str(f) and b.num_frames == 2
    one = read_bvh(f, max_frames=1)
    assert one.num_frames == 1
    np.testing.assert_array_equal(one.motion[0], b.motion[0])
    assert read_bvh(f, max_frames=100).num_frames == 2
    # max_frames reads only the head: a broken tail is not looked at
    f.write_text(BASE.replace("0 0 0 90 0 0 0 0 0 0", "0 0 0 90 oops"))
    assert read_bvh(f, max_frames=1).num_frames == 1
    with pytest.raises(PrimocapError):
        read_bvh(f)
    with pytest.raises(PrimocapError, match="max_frames"):
        read_bvh(f, max_frames=0)


def test_read_bvh_bad_bytes_and_missing_file(tmp_path):
    f = tmp_path / "latin.bvh"
    f.write_bytes(BASE.replace("Head", "T\xeate").encode("latin-1"))  # not valid utf-8
    b = read_bvh(f)
    assert b.names[2].startswith("T") and b.names[2].endswith("te")
    g = tmp_path / "garbage.bvh"
    g.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(PrimocapError, match="line 1"):
        read_bvh(g)
    with pytest.raises(PrimocapError, match="nope.bvh"):
        read_bvh(tmp_path / "nope.bvh")
    with pytest.raises(PrimocapError):
        read_bvh(tmp_path)  # a directory


# ---------------------------------------------------------------- conventions
def test_rotation_orders():
    b = parse_bvh_text(BASE)
    R = b.local_rotations()
    assert R.shape == (2, 3, 3, 3) and R.dtype == np.float64
    np.testing.assert_allclose(R[0, 0], rz(10) @ rx(20) @ ry(30), atol=1e-12)  # Z X Y
    np.testing.assert_allclose(R[0, 1], rx(40) @ ry(50) @ rz(60), atol=1e-12)  # X Y Z
    np.testing.assert_allclose(R[0, 2], ry(70), atol=1e-12)  # a single channel
    np.testing.assert_allclose(R[1, 0], rz(90), atol=1e-12)
    np.testing.assert_allclose(R[1, 1], np.eye(3), atol=1e-12)
    # not the reversed product
    assert not np.allclose(R[0, 0], ry(30) @ rx(20) @ rz(10))


def test_joint_without_rotation_channels_is_identity():
    text = (
        BASE.replace("CHANNELS 1 Yrotation", "CHANNELS 0")
        .replace("40 50 60 70\n", "40 50 60\n")
        .replace("90 0 0 0 0 0 0\n", "90 0 0 0 0 0\n")
    )
    b = parse_bvh_text(text)
    np.testing.assert_array_equal(b.local_rotations()[:, 2], np.broadcast_to(np.eye(3), (2, 3, 3)))


def test_forward_kinematics_90_degrees():
    b = parse_bvh_text(BASE)
    G, p = b.forward_kinematics()
    assert G.shape == (2, 3, 3, 3) and p.shape == (2, 3, 3)
    # frame 1: root at the origin turned 90 deg about Z: +Y offsets point along -X
    np.testing.assert_allclose(p[1], [[0, 0, 0], [-10, 0, 0], [-15, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(G[1, 2], rz(90), atol=1e-12)
    # frame 0 against the textbook recursion
    Gn, pn = naive_fk(b.local_rotations()[0], b.local_translations()[0], b.parents)
    np.testing.assert_allclose(G[0], Gn, atol=1e-12)
    np.testing.assert_allclose(p[0], pn, atol=1e-12)
    np.testing.assert_allclose(p[0, 0], [1, 2, 3])  # root position channels
    R0 = rz(10) @ rx(20) @ ry(30)
    np.testing.assert_allclose(p[0, 1], [1, 2, 3] + R0 @ [0, 10, 0], atol=1e-12)
    np.testing.assert_allclose(p[0, 2], p[0, 1] + R0 @ rx(40) @ ry(50) @ rz(60) @ [0, 5, 0], atol=1e-12)


def test_position_channels_replace_offsets():
    text = """HIERARCHY
ROOT joint_Root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Hips
  {
    OFFSET 0.8 93.9 -452.2
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    JOINT Spine
    {
      OFFSET 15 7 9
      CHANNELS 2 Yposition Xrotation
      End Site
      {
        OFFSET 1 0 0
      }
    }
  }
}
MOTION
Frames:\t1
Frame Time:\t0.0333333
5 6 7 0 0 90  -0.5 93.5 -9.0 0 0 0  3.5 0
"""
    b = parse_bvh_text(text, "bandai_like.bvh")
    t = b.local_translations()
    assert t.shape == (1, 3, 3)
    np.testing.assert_allclose(t[0, 0], [5, 6, 7])  # root position
    np.testing.assert_allclose(t[0, 1], [-0.5, 93.5, -9.0])  # channels replace the offset
    np.testing.assert_allclose(t[0, 2], [15, 3.5, 9])  # only Y replaced
    G, p = b.forward_kinematics()
    Rroot = ry(90)
    np.testing.assert_allclose(p[0, 1], [5, 6, 7] + Rroot @ [-0.5, 93.5, -9.0], atol=1e-9)
    # the rest pose uses OFFSETs only
    np.testing.assert_allclose(b.rest_positions()[1], [0.8, 93.9, -452.2])
    np.testing.assert_allclose(b.end_site_positions_rest()[2], [16.8, 100.9, -443.2])


def test_deep_chain_no_recursion_limit():
    depth = 3000
    parts = ["HIERARCHY"]
    for i in range(depth):
        parts.append(f"{'ROOT' if i == 0 else 'JOINT'} j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation")
    parts.append("End Site\n{\nOFFSET 0 1 0\n}")
    parts.append("}\n" * depth)
    parts.append(f"MOTION\nFrames: 1\nFrame Time: 0.1\n{' '.join(['0'] * depth)}\n")
    b = parse_bvh_text("\n".join(parts))
    assert b.num_joints == depth and b.parents[-1] == depth - 2
    np.testing.assert_allclose(b.rest_positions()[-1], [0, depth, 0])


def test_motion_parse_is_fast():
    rng = np.random.default_rng(0)
    F, J = 3000, 22
    header = ["HIERARCHY"]
    for j in range(J):
        header.append(f"{'ROOT' if j == 0 else 'JOINT'} J{j}\n{{\n OFFSET 1 2 3")
        header.append(" CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
    header.append("}\n" * J)
    values = rng.normal(size=(F, 6 * J)) * 50
    body = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in values)
    text = "\n".join(header) + f"MOTION\nFrames: {F}\nFrame Time: 0.0333333\n{body}\n"
    t0 = time.perf_counter()
    b = parse_bvh_text(text)
    elapsed = time.perf_counter() - t0
    assert b.motion.shape == (F, 132)
    np.testing.assert_allclose(b.motion, values, atol=1e-6)
    assert elapsed < 0.4, f"parsing 3000x132 took {elapsed:.3f} s"  # ~0.05 s when idle


# ---------------------------------------------------------------- errors
def _sub(old: str, new: str, count: int = 1) -> str:
    assert old in BASE
    return BASE.replace(old, new, count)


_DATA1 = "1 2 3 10 20 30 40 50 60 70"
_DATA2 = "0 0 0 90 0 0 0 0 0 0"
BAD_CASES = {
    "empty": ("", 1, "empty"),
    "blank only": ("\n \n\t\n", 1, "empty"),
    "missing HIERARCHY": (BASE.split("\n", 1)[1], 1, "HIERARCHY"),
    "zero joints": ("HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.1\n1\n", 2, "no joints"),
    "ROOT without name": (_sub("ROOT Hips", "ROOT"), 2, "without a name"),
    "missing brace after JOINT": (_sub("JOINT Spine\n  {\n", "JOINT Spine\n"), 7, "expected '{'"),
    "unclosed braces (MOTION)": (_sub("      }\n    }\n", "      }\n"), 20, "unbalanced"),
    "unclosed braces (EOF)": (BASE[: BASE.index("  }\n}\nMOTION")], 18, "unbalanced"),
    "extra closing brace": (_sub("}\nMOTION", "}\n}\nMOTION"), 21, "unbalanced"),
    "OFFSET with 2 numbers": (_sub("OFFSET 0 10 0", "OFFSET 0 10"), 8, "3 numbers, found 2"),
    "OFFSET with 4 numbers": (_sub("OFFSET 0 10 0", "OFFSET 0 10 0 1"), 8, "3 numbers, found 4"),
    "non-numeric OFFSET": (_sub("OFFSET 0 10 0", "OFFSET 0 1O 0"), 8, "non-numeric"),
    "NaN OFFSET": (_sub("OFFSET 0 10 0", "OFFSET 0 nan 0"), 8, "non-finite"),
    "missing OFFSET": (_sub("    OFFSET 0 10 0\n", ""), 18, "no OFFSET"),
    "unknown channel": (_sub("Xrotation Yrotation Zrotation", "Xrotation Wrotation Zrotation"), 9, "unknown channel"),
    "channel count too big": (_sub("CHANNELS 3 Xrotation", "CHANNELS 4 Xrotation"), 9, "says 4 but lists 3"),
    "channel count too small": (_sub("CHANNELS 3 Xrotation", "CHANNELS 2 Xrotation"), 9, "says 2 but lists 3"),
    "channel count not a number": (_sub("CHANNELS 3 Xrotation", "CHANNELS three Xrotation"), 9, "channel count"),
    "duplicate channel": (
        _sub("Xrotation Yrotation Zrotation", "Xrotation Xrotation Zrotation"),
        9,
        "duplicate channel",
    ),
    "duplicate joint name": (_sub("JOINT Head", "JOINT Spine"), 10, "duplicate joint name 'Spine'"),
    "garbage in joint": (_sub("    OFFSET 0 10 0\n", "    OFFSET 0 10 0\n    BOGUS\n"), 9, "unexpected 'BOGUS'"),
    "two ROOTs": (_sub("}\nMOTION", "}\nROOT Other\n{\n OFFSET 0 0 0\n}\nMOTION"), 21, "more than one ROOT"),
    "missing MOTION": (BASE[: BASE.index("MOTION")], 20, "missing MOTION"),
    "missing Frames": (_sub("Frames: 2\n", ""), 22, "Frames"),
    "Frames not a number": (_sub("Frames: 2", "Frames: two"), 22, "invalid Frames"),
    "Frames negative": (_sub("Frames: 2", "Frames: -3"), 22, "negative"),
    "zero frames": (_sub("Frames: 2", "Frames: 0"), 22, "no frames"),
    "missing Frame Time": (_sub("Frame Time: 0.04\n", ""), 23, "Frame Time"),
    "Frame Time zero": (_sub("Frame Time: 0.04", "Frame Time: 0"), 23, "positive"),
    "Frame Time negative": (_sub("Frame Time: 0.04", "Frame Time: -0.04"), 23, "positive"),
    "Frame Time nan": (_sub("Frame Time: 0.04", "Frame Time: nan"), 23, "positive"),
    "Frame Time inf": (_sub("Frame Time: 0.04", "Frame Time: inf"), 23, "positive"),
    "Frame Time text": (_sub("Frame Time: 0.04", "Frame Time: fast"), 23, "invalid Frame Time"),
    "too few values": (_sub(_DATA2, "0 0 0 90 0 0 0 0 0"), 25, "expected 10 values, found 9"),
    "too many values": (_sub(_DATA1, _DATA1 + " 80"), 24, "expected 10 values, found 11"),
    "truncated mid-line": (BASE[: BASE.index(_DATA2) + 7], 25, "expected 10 values, found 4"),
    "truncated (lines)": (_sub("Frames: 2", "Frames: 5"), 25, "found 2 frames, 'Frames:' declares 5"),
    "more data lines": (_sub("Frames: 2", "Frames: 1") + _DATA2 + "\n", 25, "more data than 'Frames:' declares (1)"),
    "non-numeric data": (_sub(_DATA2, "0 0 0 90 0 x 0 0 0 0"), 25, "non-numeric value 'x'"),
    "NaN in data": (_sub(_DATA1, "1 2 3 10 20 30 40 NaN 60 70"), 24, "non-finite"),
    "inf in data": (_sub(_DATA2, "0 0 0 90 0 0 0 0 0 -inf"), 25, "non-finite"),
    "no channels at all": (
        "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 0\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n\n",
        9,
        "no CHANNELS",
    ),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_malformed_raises_with_line_and_path(case):
    text, line, what = BAD_CASES[case]
    with pytest.raises(PrimocapError) as info:
        parse_bvh_text(text, "bad/file.bvh")
    msg = str(info.value)
    assert msg.startswith("bad/file.bvh: "), msg
    assert f"line {line}:" in msg, msg
    assert what in msg, msg


def test_line_numbers_are_exact():
    # the helper agrees with the table for a couple of cases (guards against miscounting)
    assert line_of(BASE, "MOTION") == 21 and line_of(BASE, _DATA1) == 24
    assert line_of(BASE, "CHANNELS 3") == 9


def test_one_extra_frame_line_is_accepted_with_warning():
    text = _sub("Frames: 2", "Frames: 1")
    with pytest.warns(UserWarning, match="declares 1 frames but the file has 2"):
        b = parse_bvh_text(text, "offbyone.bvh")
    assert b.num_frames == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_bvh_text(text, max_frames=1).num_frames == 1


# ---------------------------------------------------------------- real files
def _bone_lengths_preserved(b: Bvh, frames=slice(None, None, 97)):
    _, p = b.forward_kinematics()
    t = b.local_translations()
    for j in range(1, b.num_joints):
        d = np.linalg.norm(p[frames, j] - p[frames, b.parents[j]], axis=-1)
        np.testing.assert_allclose(d, np.linalg.norm(t[frames, j], axis=-1), atol=1e-6)


def _with_frames(rows: list[str]) -> Bvh:
    head = BASE.split("MOTION")[0]
    return parse_bvh_text(head + f"MOTION\nFrames: {len(rows)}\nFrame Time: 0.04\n" + "\n".join(rows) + "\n")


def test_calibration_frames():
    """Leading frames with the moving rotation channels exactly 0, before a frame far from them."""
    motion = ["1 2 3 10 20 30 40 50 0 70", "1 2 3 12 20 30 41 50 0 71"]
    assert _with_frames(motion).calibration_frames() == 0
    # one rest frame (the Spine's Z channel never moves, so it does not count): left out
    b = _with_frames(["1 2 3 0 0 0 0 0 0 0", *motion])
    assert b.calibration_frames() == 1
    out = b.without_first(1)
    assert out.num_frames == 2 and out.timestamps[0] == 0.0
    np.testing.assert_array_equal(out.motion, b.motion[1:])
    np.testing.assert_array_equal(out.local_rotations(), b.local_rotations()[1:])
    assert _with_frames(["0 0 0 0 0 0 0 0 0 0", "0 0 0 0 0 0 0 0 0 0", *motion]).calibration_frames() == 2
    # of the six moving rotation channels, one off 0 is 83 % at rest, two 67 %
    assert _with_frames(["1 2 3 0 5 0 0 0 0 0", *motion]).calibration_frames() == 0
    assert _with_frames(["1 2 3 0 5 0 0 0 0 0", *motion]).calibration_frames(zero_share=0.8) == 1
    assert _with_frames(["1 2 3 0 5 0 0 0 0 3", *motion]).calibration_frames(zero_share=0.8) == 0
    # a motion that leaves the rest pose smoothly keeps its first frame
    assert _with_frames(["1 2 3 0 0 0 0 0 0 0", "1 2 3 2 1 0 3 0 0 1", *motion]).calibration_frames() == 0
    # nothing but the rest pose, or nothing moving at all: nothing to leave out
    assert _with_frames(["1 2 3 0 0 0 0 0 0 0"] * 3).calibration_frames() == 0
    with pytest.raises(PrimocapError, match="cannot leave out 2 of 2"):
        _with_frames(motion).without_first(2)


def test_real_cmu_01_01(cmu_dev):
    b = read_bvh(cmu_dev / "01_01.bvh")
    assert b.num_frames == 2752
    assert b.frame_time == pytest.approx(1 / 120, rel=1e-4)
    assert b.num_joints == 31
    assert b.names[:6] == ["Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase"]
    assert b.names[-1] == "RThumb"
    assert b.channels[0] == ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"]
    assert b.motion.shape == (2752, 6 + 30 * 3)
    assert len(b.end_sites) == 7
    assert b.calibration_frames() == 1  # its first frame is the rest pose
    _, p = b.forward_kinematics()
    assert np.isfinite(p).all()
    _bone_lengths_preserved(b)


def test_real_boxing_toes(cmu_dev):
    # The file says 'Frames: 3069' but holds 3070 complete frame lines.
    with pytest.warns(UserWarning, match="3069"):
        b = read_bvh(cmu_dev / "Boxing_Toes.bvh")
    assert b.num_frames == 3070
    assert b.frame_time == pytest.approx(0.01)
    assert b.names == [
        "Hips",
        "Ab",
        "Chest",
        "Neck",
        "Head",
        "LeftCollar",
        "LeftShoulder",
        "LeftElbow",
        "LeftWrist",
        "RightCollar",
        "RightShoulder",
        "RightElbow",
        "RightWrist",
        "LeftHip",
        "LeftKnee",
        "LeftAnkle",
        "LeftToes",
        "RightHip",
        "RightKnee",
        "RightAnkle",
        "RightToes",
    ]
    assert b.motion.shape == (3070, 66)
    _bone_lengths_preserved(b)


def test_real_bandai(bandai_files):
    b = read_bvh(bandai_files["dataset-1_walk_happy_001.bvh"])
    assert b.num_frames == 213
    assert b.frame_time == pytest.approx(1 / 30, rel=1e-4)
    assert b.num_joints == 22 and b.names[:3] == ["joint_Root", "Hips", "Spine"]
    assert all(len(c) == 6 for c in b.channels)
    t = b.local_translations()
    # the Hips translation comes from its position channels, not from its OFFSET
    np.testing.assert_array_equal(t[:, 1], b.motion[:, 6:9])
    assert not np.allclose(t[0, 1], b.offsets[1])
    _bone_lengths_preserved(b, slice(None))


# ---------------------------------------------------------------- fuzzing
_VOCAB = [
    "{",
    "}",
    "ROOT",
    "JOINT",
    "End",
    "Site",
    "OFFSET",
    "CHANNELS",
    "MOTION",
    "HIERARCHY",
    "Frames:",
    "Frame",
    "Time:",
    "Xrotation",
    "Zposition",
    "3",
    "6",
    "0",
    "-1",
    "1e400",
    "nan",
    "inf",
    "x",
    ":",
    "\n",
    "\t",
    "\r",
    "",
    "99999999999",
    "0.0",
    "End Site",
]
_CHARS = "{} \n\t\r0123456789.-eE+:xXYZ\ufffd\x00"


@st.composite
def mutated_bvh(draw):
    text = BASE
    for _ in range(draw(st.integers(1, 4))):
        op = draw(
            st.sampled_from(["del_tok", "dup_tok", "rep_tok", "del_chr", "ins_chr", "rep_chr", "trunc", "dup_line"])
        )
        if op.endswith("tok"):
            toks = text.split(" ")
            i = draw(st.integers(0, len(toks) - 1))
            if op == "del_tok":
                del toks[i]
            elif op == "dup_tok":
                toks.insert(i, toks[i])
            else:
                toks[i] = draw(st.sampled_from(_VOCAB))
            text = " ".join(toks)
        elif op == "dup_line":
            lines = text.split("\n")
            i = draw(st.integers(0, len(lines) - 1))
            lines.insert(i, lines[i])
            text = "\n".join(lines)
        elif op == "trunc":
            text = text[: draw(st.integers(0, len(text)))]
        else:
            if not text:
                continue
            i = draw(st.integers(0, len(text) - 1))
            c = draw(st.sampled_from(_CHARS))
            if op == "del_chr":
                text = text[:i] + text[i + 1 :]
            elif op == "ins_chr":
                text = text[:i] + c + text[i:]
            else:
                text = text[:i] + c + text[i + 1 :]
    return text


def _parse_or_error(text: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            b = parse_bvh_text(text, "fuzz.bvh")
        except PrimocapError as e:
            assert str(e).startswith("fuzz.bvh: ")
            return None
    # whatever parses must be usable
    G, p = b.forward_kinematics()
    assert G.shape == (b.num_frames, b.num_joints, 3, 3) and np.isfinite(p).all()
    assert b.rest_positions().shape == (b.num_joints, 3)
    return b


@settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_bvh())
def test_fuzz_mutations_parse_or_raise_primocap_error(text):
    t0 = time.perf_counter()
    _parse_or_error(text)
    assert time.perf_counter() - t0 < 1.0


@settings(max_examples=100, deadline=None, database=None)
@given(st.text(max_size=300))
def test_fuzz_arbitrary_text(text):
    _parse_or_error(text)

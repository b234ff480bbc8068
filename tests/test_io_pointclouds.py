"""Point-cloud sequence I/O: PLY/OBJ/XYZ/NPY frames, folders, npz, validation, atomic writes."""

from __future__ import annotations

import functools
import os
import re
import struct

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from primocap.errors import PrimocapError
from primocap.io import pointclouds as pc
from primocap.io.ply import read_npy_points, read_obj_vertices, read_ply_vertices, read_vertices, read_xyz, write_ply
from primocap.io.pointclouds import (
    LazyFrames,
    PointCloudSequence,
    natural_sort_key,
    read_sequence,
    sequence_from_arrays,
    write_sequence,
)

RNG = np.random.default_rng(0)


def person_cloud(n: int, rng=RNG) -> np.ndarray:
    """About 1.7 m tall, a few dozen cm wide: passes the units check."""
    p = rng.normal(size=(n, 3)) * np.array([0.2, 0.15, 0.45]) + np.array([0.0, 0.0, 1.0])
    p[0] = [0.0, 0.0, 0.1]
    p[-1] = [0.0, 0.0, 1.8]
    return p.astype(np.float32)


def make_seq(counts=(50, 80, 65), dt=0.1) -> PointCloudSequence:
    pts = [person_cloud(n) for n in counts]
    return sequence_from_arrays(pts, np.arange(len(counts)) * dt)


# ------------------------------------------------------------------ hand-written PLY bytes

# vertex properties of mixed types around x, y, z (name, PLY type, struct code)
PROPS = [
    ("x", "double", "d"),
    ("red", "uchar", "B"),
    ("y", "float", "f"),
    ("idx", "int", "i"),
    ("z", "float", "f"),
    ("w", "ushort", "H"),
]


def hand_ply(points: np.ndarray, fmt: str, faces=None, pre_element=None) -> bytes:
    """A PLY with extra vertex properties, optional faces after the vertices and an optional
    element before them: ``pre_element`` = ("scalar" | "list", count)."""
    lines = ["ply", f"format {fmt} 1.0", "comment hand made", "obj_info test"]
    if pre_element:
        kind, cnt = pre_element
        lines.append(f"element camera {cnt}")
        if kind == "list":
            lines.append("property list uchar int ids")
        else:
            lines += ["property float view_x", "property uint16 flags"]
    lines.append(f"element vertex {len(points)}")
    lines += [f"property {t} {n}" for n, t, _ in PROPS]
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    head = ("\n".join(lines) + "\n").encode("ascii")
    if fmt == "ascii":
        body = []
        if pre_element:
            kind, cnt = pre_element
            body += ["2 7 8" if kind == "list" else "0.5 3"] * cnt
        for i, (x, y, z) in enumerate(points.tolist()):
            body.append(f"{x!r} {i % 256} {y!r} {i} {z!r} 7")
        if faces is not None:
            body += [f"3 {a} {b} {c}" for a, b, c in faces]
        return head + ("\n".join(body) + "\n").encode("ascii")
    e = "<" if fmt == "binary_little_endian" else ">"
    body = b""
    if pre_element:
        kind, cnt = pre_element
        if kind == "list":
            body += struct.pack(e + "Bii", 2, 7, 8) * cnt
        else:
            body += struct.pack(e + "fH", 0.5, 3) * cnt
    rowfmt = e + "".join(c for _, _, c in PROPS)
    for i, (x, y, z) in enumerate(points.tolist()):
        body += struct.pack(rowfmt, x, i % 256, y, i, z, 7)
    if faces is not None:
        for f in faces:
            body += struct.pack(e + "Biii", 3, *f)
    return head + body


FORMATS = ["ascii", "binary_little_endian", "binary_big_endian"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_read_hand_written_ply(tmp_path, fmt):
    pts = person_cloud(37)
    f = tmp_path / "a.ply"
    f.write_bytes(hand_ply(pts, fmt, faces=[(0, 1, 2), (2, 3, 4)]))
    out = read_ply_vertices(f)
    assert out.shape == (37, 3) and out.dtype == np.float64
    np.testing.assert_allclose(out, pts, rtol=0, atol=1e-6)


@pytest.mark.parametrize("fmt", FORMATS)
def test_read_ply_scalar_element_before_vertex(tmp_path, fmt):
    pts = person_cloud(9)
    f = tmp_path / "a.ply"
    f.write_bytes(hand_ply(pts, fmt, pre_element=("scalar", 4)))
    np.testing.assert_allclose(read_ply_vertices(f), pts, atol=1e-6)


def test_read_ply_list_element_before_vertex(tmp_path):
    pts = person_cloud(9)
    f = tmp_path / "a.ply"
    f.write_bytes(hand_ply(pts, "ascii", pre_element=("list", 3)))
    np.testing.assert_allclose(read_ply_vertices(f), pts, atol=1e-6)  # ascii: line based, fine
    f.write_bytes(hand_ply(pts, "binary_little_endian", pre_element=("list", 3)))
    with pytest.raises(PrimocapError, match="unsupported.*'camera'.*list property.*before 'vertex'"):
        read_ply_vertices(f)


def test_read_ply_zero_vertices_and_crlf(tmp_path):
    f = tmp_path / "e.ply"
    f.write_bytes(
        b"ply\r\nformat ascii 1.0\r\nelement vertex 0\r\nproperty float x\r\n"
        b"property float y\r\nproperty float z\r\nend_header\r\n"
    )
    assert read_ply_vertices(f).shape == (0, 3)
    f.write_bytes(
        b"ply\r\nformat ascii 1.0\r\nelement vertex 1\r\nproperty float x\r\n"
        b"property float y\r\nproperty float z\r\nend_header\r\n1 2 3\r\n"
    )
    np.testing.assert_array_equal(read_ply_vertices(f), [[1, 2, 3]])


def test_trimesh_written_ply_is_read(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    f = tmp_path / "tm.ply"
    mesh.export(f, file_type="ply", encoding="binary")
    np.testing.assert_allclose(read_ply_vertices(f), mesh.vertices, atol=1e-6)
    f2 = tmp_path / "tm_ascii.ply"
    mesh.export(f2, file_type="ply", encoding="ascii")
    np.testing.assert_allclose(read_ply_vertices(f2), mesh.vertices, atol=1e-6)


@pytest.mark.parametrize("binary", [True, False])
def test_write_ply_read_by_trimesh(tmp_path, binary):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    f = tmp_path / "out.ply"
    write_ply(f, mesh.vertices, mesh.faces, binary=binary)
    back = trimesh.load(f, process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(read_ply_vertices(f), mesh.vertices, atol=1e-6)
    # points only, replaced in place (force semantics at this level), no temp left
    write_ply(f, mesh.vertices[:5], binary=binary)
    assert read_ply_vertices(f).shape == (5, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]


def test_write_ply_bad_arrays(tmp_path):
    with pytest.raises(PrimocapError, match=r"vertices must be .*\(N, 3\)"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    with pytest.raises(PrimocapError, match="face indices"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 3)), np.array([[0, 1, 9]]))
    assert not (tmp_path / "x.ply").exists()


HEADER = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize(
    "data, fragment",
    [
        (b"PLY\nformat ascii 1.0\n", "not a PLY file"),
        (b"\x89PNG\r\n\x1a\n", "not a PLY file"),
        (b"", "not a PLY file"),
        (HEADER + b"1 2 3\n4 5 6\n", "no 'end_header'"),
        (HEADER.replace(b"property float z\n", b"") + b"end_header\n1 2\n3 4\n", "no z property"),
        (
            HEADER.replace(b"property float y\nproperty float z\n", b"property float q\n") + b"end_header\n1 2\n3 4\n",
            "no y/z properties",
        ),
        (HEADER + b"end_header\n1 2 3\n", "header says 2 vertices, the data holds 1"),
        (HEADER + b"end_header\n1 2 3\n4 five 6\n", "line 9: non-numeric value 'five'"),
        (HEADER + b"end_header\n1 2 3\n4 5\n", "line 9: vertex 1 has 2 values, expected 3"),
        (HEADER.replace(b"ascii", b"binary_middle_endian") + b"end_header\n", "unsupported format"),
        (HEADER.replace(b"float y", b"float128 y") + b"end_header\n", "malformed property"),
        (HEADER.replace(b"vertex 2", b"vertex -2") + b"end_header\n", "negative element count"),
        (HEADER.replace(b"vertex 2", b"vertex two") + b"end_header\n", "not an integer"),
        (HEADER.replace(b"element vertex 2", b"element point 2") + b"end_header\n", "no 'vertex' element"),
        (b"ply\nelement vertex 0\nproperty float x\nend_header\n", "no 'format' line"),
        (HEADER + b"elephant 3\nend_header\n", "unknown keyword 'elephant'"),
        (HEADER.replace(b"format ascii", b"format \xff\xfe") + b"end_header\n", "not ASCII"),
    ],
)
def test_ply_errors(tmp_path, data, fragment):
    f = tmp_path / "bad.ply"
    f.write_bytes(data)
    with pytest.raises(PrimocapError, match=None) as ei:
        read_ply_vertices(f)
    assert fragment in str(ei.value)
    assert str(f) in str(ei.value)


def test_ply_binary_truncated_counts(tmp_path):
    pts = person_cloud(10)
    data = hand_ply(pts, "binary_big_endian")
    f = tmp_path / "t.ply"
    f.write_bytes(data[:-30])  # row size 23 bytes: 8 full rows left
    with pytest.raises(PrimocapError, match="header says 10 vertices, the data holds 8"):
        read_ply_vertices(f)
    f.write_bytes(data.replace(b"element vertex 10", b"element vertex 99999999999999999999"))
    with pytest.raises(PrimocapError, match="header says 99999999999999999999 vertices, the data holds 10"):
        read_ply_vertices(f)


def test_missing_and_folder_file(tmp_path):
    with pytest.raises(PrimocapError, match="does not exist"):
        read_ply_vertices(tmp_path / "nope.ply")
    with pytest.raises(PrimocapError, match="is a folder"):
        read_ply_vertices(tmp_path)


def test_obj_xyz_npy_readers(tmp_path):
    o = tmp_path / "a.obj"
    o.write_text("# obj\nmtllib x.mtl\nv 1 2 3\nvn 0 0 1\nv 4 5 6 1.0\nvt 0.5 0.5\nf 1 2 1\n")
    np.testing.assert_array_equal(read_obj_vertices(o), [[1, 2, 3], [4, 5, 6]])
    o.write_text("v 1 2 3\nv 4 5\n")
    with pytest.raises(PrimocapError, match="line 2: malformed vertex line"):
        read_obj_vertices(o)
    o.write_text("v 1 2 3\n\nv 4 x 6\n")
    with pytest.raises(PrimocapError, match="line 3: non-numeric"):
        read_obj_vertices(o)

    x = tmp_path / "a.xyz"
    x.write_text("x,y,z,intensity\n1,2,3,9\n# comment\n4.5 5 6 7 8\n\n7\t8\t9\n")
    np.testing.assert_array_equal(read_xyz(x), [[1, 2, 3], [4.5, 5, 6], [7, 8, 9]])
    x.write_text("1 2 3\n1 2\n")
    with pytest.raises(PrimocapError, match="line 2: expected at least 3 columns"):
        read_xyz(x)
    x.write_text("1 2 3\n1 b 2\n")
    with pytest.raises(PrimocapError, match="line 2: non-numeric"):
        read_xyz(x)

    n = tmp_path / "a.npy"
    np.save(n, np.ones((4, 3), np.float32))
    assert read_npy_points(n).shape == (4, 3)
    np.save(n, np.ones((4, 2)))
    with pytest.raises(PrimocapError, match=r"shape \(N, 3\), got \(4, 2\)"):
        read_npy_points(n)
    np.save(n, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(PrimocapError, match="cannot read .npy"):
        read_npy_points(n)
    n.write_bytes(b"garbage")
    with pytest.raises(PrimocapError, match="cannot read .npy"):
        read_npy_points(n)
    with pytest.raises(PrimocapError, match="unsupported point file type '.pcd'"):
        read_vertices(tmp_path / "a.pcd")


# ------------------------------------------------------------------ sequences


def test_sequence_api():
    seq = make_seq((5, 8, 3, 6))
    assert seq.num_frames == 4
    np.testing.assert_array_equal(seq.lengths, [5, 8, 3, 6])
    assert seq.duration == pytest.approx(0.3)
    pts, lengths = seq.packed()
    assert pts.shape == (22, 3) and pts.dtype == np.float32
    np.testing.assert_array_equal(pts[5:13], seq.points[1])
    padded, lens = seq.padded()
    assert padded.shape == (4, 8, 3) and padded.dtype == torch.float32 and lens.dtype == torch.long
    assert torch.equal(padded[2, :3], torch.from_numpy(seq.points[2]))
    assert torch.count_nonzero(padded[2, 3:]) == 0
    sub = seq.subset([0, 2])
    np.testing.assert_array_equal(sub.lengths, [5, 3])
    np.testing.assert_allclose(sub.timestamps, [0.0, 0.2])
    assert seq.subset(slice(1, None)).num_frames == 3
    assert seq.subset(np.array([True, False, False, True])).num_frames == 2
    with pytest.raises(PrimocapError, match=r"frame 1: points must be .*\(N, 3\)"):
        sequence_from_arrays([np.zeros((3, 3)), np.zeros((3, 2))], [0, 1])


def test_npz_round_trip(tmp_path):
    seq = make_seq((40, 75, 52, 61))
    out = write_sequence(tmp_path / "s.npz", seq)
    back = read_sequence(out)
    assert back.num_frames == 4 and back.source == str(out)
    np.testing.assert_array_equal(back.lengths, seq.lengths)
    for a, b in zip(back.points, seq.points):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.timestamps, seq.timestamps)
    with np.load(out, allow_pickle=False) as z:
        assert sorted(z.files) == ["lengths", "points", "timestamps"]


@pytest.mark.parametrize("layout", ["npz-deflated", "npz-stored", "npz-f8", "ply-folder"])
def test_streamed_reading_matches_eager(tmp_path, layout):
    seq = make_seq((40, 75, 52, 61))
    if layout == "npz-deflated":
        path = write_sequence(tmp_path / "s.npz", seq)
    elif layout == "ply-folder":
        path = write_sequence(tmp_path / "s", seq, format="ply")
    else:
        pts, lengths = seq.packed()
        path = _npz(
            tmp_path / "s.npz",
            points=pts.astype(np.float64 if layout == "npz-f8" else np.float32),
            lengths=lengths,
            timestamps=seq.timestamps,
        )
    eager, lazy = read_sequence(path), read_sequence(path, stream=True)
    assert isinstance(lazy.points, LazyFrames) and not isinstance(eager.points, LazyFrames)
    assert lazy.num_frames == 4 and lazy.source == eager.source
    np.testing.assert_array_equal(lazy.lengths, seq.lengths)
    np.testing.assert_array_equal(lazy.timestamps, eager.timestamps)
    for i in (0, 3, 1, -1, 2):  # any order, negative indices
        a = lazy.points[i]
        assert a.dtype == np.float32 and a.flags.writeable
        np.testing.assert_array_equal(a, eager.points[i])
    a = lazy.points[1]
    a[:] = 0  # a fresh array per read: nothing is shared or cached
    np.testing.assert_array_equal(lazy.points[1], eager.points[1])
    sub = lazy.subset([3, 1])
    assert isinstance(sub.points, LazyFrames) and sub.num_frames == 2
    np.testing.assert_array_equal(sub.points[0], eager.points[3])
    assert [len(p) for p in lazy.points[1:3]] == [75, 52]
    with pytest.raises(IndexError):
        lazy.points[4]
    # units are applied on reading
    mm = sequence_from_arrays([p * 1000 for p in seq.points], seq.timestamps)
    back = read_sequence(write_sequence(tmp_path / "mm.npz", mm), units="mm", stream=True)
    np.testing.assert_allclose(back.points[2], seq.points[2], atol=1e-6)


def test_streamed_reading_validates_every_frame(tmp_path):
    seq = make_seq((30, 30, 30))
    seq.points[2][4] = np.nan
    folder = write_sequence(tmp_path / "nan", seq, format="ply")
    with pytest.raises(PrimocapError, match=r"frame 2 \(frame_00002.ply\) has 1 points with NaN"):
        read_sequence(folder, stream=True)
    big = sequence_from_arrays([p * 1000 for p in make_seq((30, 30)).points], [0.0, 0.1])
    with pytest.raises(PrimocapError, match="pass --units mm"):
        read_sequence(write_sequence(tmp_path / "big.npz", big), stream=True)
    # a stored npz whose 'points' member is cut short is refused up front
    pts, lengths = make_seq((30, 30)).packed()
    path = _npz(tmp_path / "short.npz", points=pts, lengths=np.array([30, 31]), timestamps=np.array([0.0, 0.1]))
    with pytest.raises(PrimocapError, match="'lengths' sums to 61 but 'points' has 60 rows"):
        read_sequence(path, stream=True)


def test_lazy_frames_api():
    calls = []
    frames = LazyFrames(3, lambda i: calls.append(i) or np.full((i + 1, 3), float(i), np.float32), np.array([1, 2, 3]))
    seq = PointCloudSequence(frames, np.array([0.0, 0.1, 0.2]))
    np.testing.assert_array_equal(seq.lengths, [1, 2, 3])
    assert calls == []  # known lengths need no reads
    assert seq.points[-1].shape == (3, 3) and calls == [2]
    assert seq.points.scaled(2.0)[1][0, 0] == 2.0
    assert [len(p) for p in frames] == [1, 2, 3]


def test_ply_folder_round_trip(tmp_path):
    seq = make_seq((40, 75, 52))
    seq.timestamps = np.array([0.0, 0.0333333333333, 0.07])
    out = write_sequence(tmp_path / "frames", seq, format="ply")
    names = sorted(p.name for p in out.iterdir())
    assert names == ["frame_00000.ply", "frame_00001.ply", "frame_00002.ply", "timestamps.txt"]
    back = read_sequence(out)
    np.testing.assert_array_equal(back.timestamps, seq.timestamps)
    for i, (a, b) in enumerate(zip(back.points, seq.points)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(trimesh.load(out / f"frame_{i:05d}.ply").vertices, b, atol=1e-7)
    assert back.frame_names[1] == "frame_00001.ply"


def _folder(tmp_path, names, counts=None, ext_writer=None):
    d = tmp_path / "seq"
    d.mkdir()
    counts = counts or [30] * len(names)
    clouds = {}
    for name, n in zip(names, counts):
        p = person_cloud(n)
        clouds[name] = p
        f = d / name
        if f.suffix == ".ply":
            write_ply(f, p)
        elif f.suffix == ".npy":
            np.save(f, p)
        elif f.suffix == ".xyz":
            np.savetxt(f, p)
        elif f.suffix == ".obj":
            f.write_text("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in p.tolist()) + "f 1 2 3\n")
    return d, clouds


def test_natural_sort_and_input_fps(tmp_path):
    names = ["frame_10.ply", "frame_2.ply", "frame_1.ply", "frame_100.ply"]
    d, clouds = _folder(tmp_path, names, counts=[31, 32, 33, 34])
    (d / "notes.txt").write_text("ignored")
    (d / ".hidden.ply").write_text("ignored")
    with pytest.raises(PrimocapError) as ei:
        read_sequence(d)
    msg = str(ei.value)
    assert "no timestamps" in msg and "timestamps.txt" in msg and "frames.csv" in msg and "--input-fps" in msg
    seq = read_sequence(d, input_fps=25)
    assert seq.frame_names == ["frame_1.ply", "frame_2.ply", "frame_10.ply", "frame_100.ply"]
    np.testing.assert_array_equal(seq.lengths, [33, 32, 31, 34])
    np.testing.assert_allclose(seq.timestamps, [0, 0.04, 0.08, 0.12])
    assert sorted(["b10", "b9", "a", "B2"], key=natural_sort_key) == ["a", "B2", "b9", "b10"]
    with pytest.raises(PrimocapError, match="--input-fps must be a positive number"):
        read_sequence(d, input_fps=0)


def test_mixed_formats_and_timestamps_txt(tmp_path):
    names = ["f0.ply", "f1.xyz", "f2.npy", "f3.obj"]
    d, clouds = _folder(tmp_path, names, counts=[20, 21, 22, 23])
    (d / "timestamps.txt").write_text("# seconds\n1.0\n1.5\n\n2.25\n3\n")
    seq = read_sequence(d)
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.5, 2.25, 3.0])
    for name, p in zip(seq.frame_names, seq.points):
        np.testing.assert_allclose(p, clouds[name], atol=1e-6)
    with pytest.raises(PrimocapError, match="--input-fps was given but the folder has timestamps.txt"):
        read_sequence(d, input_fps=30)


def test_frames_csv(tmp_path):
    d, _ = _folder(tmp_path, ["a_1.ply", "a_2.ply", "a_3.ply"])
    (d / "frames.csv").write_text("file,timestamp\na_3.ply,0.3\na_1.ply,0.1\na_2.ply,0.2\n")
    seq = read_sequence(d)
    np.testing.assert_allclose(seq.timestamps, [0.1, 0.2, 0.3])
    (d / "frames.csv").write_text("file,timestamp\na_3.ply,0.3\na_1.ply,0.1\nzz.ply,0.2\n")
    with pytest.raises(PrimocapError, match="no row for a_2.ply; rows for missing files zz.ply"):
        read_sequence(d)
    (d / "frames.csv").write_text("name,time\na_1.ply,0.1\n")
    with pytest.raises(PrimocapError, match="header 'file,timestamp'"):
        read_sequence(d)
    (d / "frames.csv").write_text("file,timestamp\na_1.ply,0.1\na_2.ply,abc\na_3.ply,0.3\n")
    with pytest.raises(PrimocapError, match="frames.csv: line 3: 'abc' is not a number"):
        read_sequence(d)
    (d / "timestamps.txt").write_text("0\n1\n2\n")
    with pytest.raises(PrimocapError, match="both timestamps.txt and frames.csv"):
        read_sequence(d)


def test_units_scaling(tmp_path):
    seq = make_seq((30, 30))
    mm = sequence_from_arrays([p * 1000 for p in seq.points], seq.timestamps)
    write_sequence(tmp_path / "mm.npz", mm)
    with pytest.raises(PrimocapError, match=r"spans \d{4}\.\d m: are the points in millimetres\? pass --units mm"):
        read_sequence(tmp_path / "mm.npz")
    back = read_sequence(tmp_path / "mm.npz", units="mm")
    np.testing.assert_allclose(back.points[0], seq.points[0], rtol=1e-6, atol=1e-6)
    cm = sequence_from_arrays([p * 100 for p in seq.points], seq.timestamps)
    write_sequence(tmp_path / "cm.npz", cm)
    with pytest.raises(PrimocapError, match="centimetres\\? pass --units cm"):
        read_sequence(tmp_path / "cm.npz")
    np.testing.assert_allclose(read_sequence(tmp_path / "cm.npz", units="cm").points[1], seq.points[1], atol=1e-6)
    tiny = sequence_from_arrays([p * 0.001 for p in seq.points], seq.timestamps)
    write_sequence(tmp_path / "tiny.npz", tiny)
    with pytest.raises(PrimocapError, match="too small.*metres"):
        read_sequence(tmp_path / "tiny.npz")
    with pytest.raises(PrimocapError, match="even with --units cm"):
        read_sequence(tmp_path / "mm.npz", units="cm")
    with pytest.raises(PrimocapError, match="unknown units 'km'"):
        read_sequence(tmp_path / "mm.npz", units="km")


def _npz(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("stream", [False, True], ids=["eager", "stream"])
def test_npz_errors(tmp_path, stream):
    read_sequence = functools.partial(pc.read_sequence, stream=stream)
    p3 = np.concatenate([person_cloud(10), person_cloud(12)])
    good = dict(points=p3, lengths=np.array([10, 12]), timestamps=np.array([0.0, 0.1]))
    read_sequence(_npz(tmp_path / "ok.npz", **good))
    cases = [
        (dict(points=p3), "no 'lengths', 'timestamps' arrays"),
        (dict(good, lengths=np.array([10, 11])), "'lengths' sums to 21 but 'points' has 22 rows"),
        (dict(good, lengths=np.array([23, -1])), "negative value -1 for frame 1"),
        (dict(good, timestamps=np.array([0.0, 0.1, 0.2])), "'timestamps' has 3 entries but 'lengths' has 2"),
        (dict(good, lengths=np.array([10.0, 12.0])), "'lengths' must be a 1-D integer array"),
        (dict(good, points=p3[:, :2]), r"'points' must be a float array of shape \(N, 3\), got shape \(22, 2\)"),
        (dict(good, timestamps=np.array(["a", "b"])), "'timestamps' must be a 1-D float array"),
        (dict(good, lengths=np.array([0, 22])), r"frame 0 has no points"),
        (dict(good, timestamps=np.array([0.1, 0.1])), "frame 0 and frame 1 have the same timestamp"),
        (dict(good, timestamps=np.array([0.2, 0.1])), "frame 1 is at 0.1 s, before frame 0 at 0.2 s"),
        (dict(good, timestamps=np.array([-0.1, 0.1])), "timestamp of frame 0 is negative"),
        (dict(good, timestamps=np.array([0.0, np.nan])), "timestamp of frame 1 is nan"),
        (dict(points=p3, lengths=np.array([22]), timestamps=np.array([0.0])), "needs at least 2 frames"),
    ]
    for i, (arrays, frag) in enumerate(cases):
        f = _npz(tmp_path / f"bad{i}.npz", **arrays)
        with pytest.raises(PrimocapError) as ei:
            read_sequence(f)
        assert frag in str(ei.value) or re.search(frag, str(ei.value)), (frag, str(ei.value))
        assert str(f) in str(ei.value)
    nanpts = p3.copy()
    nanpts[15, 1] = np.inf
    with pytest.raises(PrimocapError, match="frame 1 has 1 points with NaN or infinite"):
        read_sequence(_npz(tmp_path / "nan.npz", **dict(good, points=nanpts)))
    with pytest.raises(PrimocapError, match="frame 0 has 10 points, fewer than the minimum 11"):
        read_sequence(tmp_path / "ok.npz", min_points=11)
    single = _npz(tmp_path / "single.npz", points=p3, lengths=np.array([22]), timestamps=np.array([0.0]))
    assert read_sequence(single, allow_single_frame=True).num_frames == 1
    # object arrays are refused (no pickle)
    np.savez(tmp_path / "obj.npz", points=np.array([None]), lengths=np.array([1]), timestamps=np.array([0.0]))
    with pytest.raises(PrimocapError, match="cannot read the .npz"):
        read_sequence(tmp_path / "obj.npz")


@pytest.mark.parametrize("stream", [False, True], ids=["eager", "stream"])
def test_corrupt_npz(tmp_path, stream):
    read_sequence = functools.partial(pc.read_sequence, stream=stream)
    f = write_sequence(tmp_path / "s.npz", make_seq())
    data = f.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(PrimocapError, match="cannot read the .npz"):
        read_sequence(tmp_path / "trunc.npz")
    (tmp_path / "junk.npz").write_bytes(b"hello world")
    with pytest.raises(PrimocapError, match="not a .npz"):
        read_sequence(tmp_path / "junk.npz")
    mangled = bytearray(data)
    for k in range(60, len(mangled) - 200, 7):
        mangled[k] ^= 0x5A
    (tmp_path / "mangled.npz").write_bytes(bytes(mangled))
    with pytest.raises(PrimocapError, match="mangled.npz"):
        read_sequence(tmp_path / "mangled.npz")


def test_folder_errors(tmp_path):
    with pytest.raises(PrimocapError, match="does not exist"):
        read_sequence(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("x")
    with pytest.raises(PrimocapError, match=r"no frame files found.*\.ply, \.xyz, \.npy, \.obj"):
        read_sequence(empty, input_fps=10)

    d, _ = _folder(tmp_path, ["f_1.ply", "f_2.ply", "f_3.ply"])
    with pytest.raises(PrimocapError, match="single frame file; pass the folder"):
        read_sequence(d / "f_1.ply")
    (d / "timestamps.txt").write_text("0\n0.1\n")
    with pytest.raises(PrimocapError, match="timestamps.txt: has 2 timestamps but the folder has 3 frame files"):
        read_sequence(d)
    (d / "timestamps.txt").write_text("0\n0.1\n0.1\n")
    with pytest.raises(PrimocapError, match=r"frame 1 \(f_2.ply\) and frame 2 \(f_3.ply\) have the same timestamp"):
        read_sequence(d)
    (d / "timestamps.txt").write_text("0\n0.2\n0.1\n")
    with pytest.raises(PrimocapError, match=r"frame 2 \(f_3.ply\) is at 0.1 s, before frame 1 \(f_2.ply\)"):
        read_sequence(d)
    (d / "timestamps.txt").write_text("-1\n0.2\n0.3\n")
    with pytest.raises(PrimocapError, match=r"frame 0 \(f_1.ply\) is negative"):
        read_sequence(d)
    (d / "timestamps.txt").write_text("0\n0.1\nsoon\n")
    with pytest.raises(PrimocapError, match="timestamps.txt: line 3: 'soon' is not a number"):
        read_sequence(d)
    (d / "timestamps.txt").write_text("0\n0.1\n0.2\n")
    write_ply(d / "f_2.ply", np.zeros((0, 3)))
    with pytest.raises(PrimocapError, match=r"frame 1 \(f_2.ply\) has no points"):
        read_sequence(d)
    bad = person_cloud(30)
    bad[3, 0] = np.nan
    write_ply(d / "f_2.ply", bad)
    with pytest.raises(PrimocapError, match=r"frame 1 \(f_2.ply\) has 1 points with NaN"):
        read_sequence(d)
    write_ply(d / "f_2.ply", person_cloud(5))
    with pytest.raises(PrimocapError, match=r"frame 1 \(f_2.ply\) has 5 points, fewer than the minimum 10"):
        read_sequence(d, min_points=10)
    (d / "f_2.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n")
    with pytest.raises(PrimocapError, match=r"f_2.ply: PLY header has no 'end_header'"):
        read_sequence(d)
    (d / "f_2.ply").unlink()
    (d / "timestamps.txt").write_text("0\n0.1\n")
    single = tmp_path / "one"
    single.mkdir()
    write_ply(single / "only.ply", person_cloud(10))
    with pytest.raises(PrimocapError, match="needs at least 2 frames"):
        read_sequence(single, input_fps=30)


# ------------------------------------------------------------------ atomic writes


def _entries(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("fmt", ["npz", "ply"])
def test_write_refuses_existing_unless_force(tmp_path, fmt):
    target = tmp_path / ("out.npz" if fmt == "npz" else "out")
    write_sequence(target, make_seq((20, 20)), format=fmt)
    with pytest.raises(PrimocapError, match="--force"):
        write_sequence(target, make_seq((30, 30, 30)), format=fmt)
    assert read_sequence(target).num_frames == 2
    write_sequence(target, make_seq((30, 31, 32)), format=fmt, force=True)
    np.testing.assert_array_equal(read_sequence(target).lengths, [30, 31, 32])
    assert _entries(tmp_path) == [target.name]


def test_failed_npz_write_leaves_nothing(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_sequence(tmp_path / "s.npz", make_seq())
    assert _entries(tmp_path) == []


def test_failed_ply_folder_write_keeps_old(tmp_path, monkeypatch):
    target = tmp_path / "frames"
    write_sequence(target, make_seq((20, 20)), format="ply")
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    calls = []
    real = pc.ply_bytes

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return real(*a, **k)

    monkeypatch.setattr(pc, "ply_bytes", flaky)
    with pytest.raises(OSError, match="disk full"):
        write_sequence(target, make_seq((30, 30, 30)), format="ply", force=True)
    assert _entries(tmp_path) == ["frames"]
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before
    calls.clear()
    with pytest.raises(OSError):
        write_sequence(tmp_path / "new", make_seq((30, 30, 30)), format="ply")
    assert _entries(tmp_path) == ["frames"]


def test_write_sequence_bad_format(tmp_path):
    with pytest.raises(PrimocapError, match="unknown sequence format 'las'"):
        write_sequence(tmp_path / "x", make_seq(), format="las")


# ------------------------------------------------------------------ fuzz

_BASES = [hand_ply(person_cloud(4, np.random.default_rng(1)), f, faces=[(0, 1, 2)]) for f in FORMATS]


@st.composite
def mutated_ply(draw):
    data = bytearray(draw(st.sampled_from(_BASES)))
    for _ in range(draw(st.integers(0, 6))):
        op = draw(st.sampled_from(["flip", "insert", "delete"]))
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[i] = draw(st.integers(0, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif data:
            del data[i : i + draw(st.integers(1, 16))]
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data)


def test_fuzz_read_ply_vertices(tmp_path):
    target = tmp_path / "fuzz.ply"

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.one_of(st.binary(max_size=200), st.binary(max_size=64).map(lambda b: b"ply\n" + b), mutated_ply()))
    def run(data):
        target.write_bytes(data)
        try:
            out = read_ply_vertices(target)
        except PrimocapError:
            return
        assert isinstance(out, np.ndarray) and out.ndim == 2 and out.shape[1] == 3

    run()
    assert os.path.exists(target)

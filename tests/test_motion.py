"""primocap.data.motion: the Motion record, its npz format (no pickle), slicing and SLERP resampling."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
import torch

from primocap.data.motion import Motion, interpolate_pose, load_npz
from primocap.errors import PrimocapError
from primocap.geometry.rotations import axis_angle_to_rotmat

RNG = np.random.default_rng(0)
NAMES = ["root", "a", "b", "c"]


def rodrigues(axis, angle) -> np.ndarray:
    """Naive rotation matrix about a unit axis (numpy, float64)."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def random_rotations(*shape) -> np.ndarray:
    v = torch.as_tensor(RNG.normal(size=(*shape, 3)), dtype=torch.float64)
    return axis_angle_to_rotmat(v).numpy()


def make_motion(T=12, J=4, dt=0.1, t0=0.0, source="test.bvh") -> Motion:
    return Motion(
        timestamps=t0 + np.arange(T) * dt,
        rotations=random_rotations(T, J),
        trans=RNG.normal(size=(T, 3)),
        shape=RNG.normal(size=6),
        body_id="anny-cmu_mb",
        joint_names=NAMES[:J] if J <= len(NAMES) else [f"j{i}" for i in range(J)],
        source=source,
        licence="CC-BY-4.0 (test)",
    )


# ------------------------------------------------------------------------- record and npz
def test_dtypes_and_properties():
    m = make_motion(T=5, dt=0.25, t0=3.0)
    assert m.timestamps.dtype == np.float64
    assert m.rotations.dtype == m.trans.dtype == m.shape.dtype == np.float32
    assert m.num_frames == 5 and m.duration == pytest.approx(1.0)
    R, t, s = m.torch()
    assert R.shape == (5, 4, 3, 3) and t.shape == (5, 3) and s.shape == (6,) and R.dtype == torch.float32


def test_save_load_round_trip(tmp_path):
    m = make_motion()
    p = m.save(tmp_path / "m.npz")
    assert p == tmp_path / "m.npz" and p.is_file()
    with np.load(p, allow_pickle=False) as d:  # no pickled objects anywhere
        arrays = {k: d[k] for k in d.files}
    assert {"timestamps", "rotations", "trans", "shape", "body_model", "joint_names", "source", "licence"} <= set(
        arrays
    )
    assert all(a.dtype != object for a in arrays.values())
    assert str(arrays["body_model"]) == "anny-cmu_mb" and list(arrays["joint_names"]) == NAMES
    m2 = Motion.load(p)
    np.testing.assert_array_equal(m2.timestamps, m.timestamps)
    np.testing.assert_array_equal(m2.rotations, m.rotations)
    np.testing.assert_array_equal(m2.trans, m.trans)
    np.testing.assert_array_equal(m2.shape, m.shape)
    assert (m2.body_id, m2.joint_names, m2.source, m2.licence) == (m.body_id, m.joint_names, m.source, m.licence)
    # no temporary left behind by the atomic write
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.npz"]


def test_save_refuses_to_overwrite(tmp_path):
    m = make_motion()
    p = m.save(tmp_path / "m.npz")
    before = p.read_bytes()
    with pytest.raises(PrimocapError, match="--force"):
        make_motion().save(p)
    assert p.read_bytes() == before
    make_motion(T=3).save(p, force=True)
    assert Motion.load(p).num_frames == 3


def test_from_npz_defaults(tmp_path):
    m = make_motion()
    p = tmp_path / "min.npz"
    np.savez(
        p,
        timestamps=m.timestamps,
        rotations=m.rotations,
        trans=m.trans,
        shape=m.shape,
        body_model=np.array(m.body_id),
        joint_names=np.array(m.joint_names),
    )
    m2 = Motion.load(p)
    assert m2.source == str(p) and m2.licence == "unknown"


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(rotations=np.zeros((12, 4, 3))), "rotations"),
        (dict(rotations=np.zeros((11, 4, 3, 3))), "rotations"),
        (dict(rotations=np.zeros((12, 5, 3, 3))), "rotations"),
        (dict(trans=np.zeros((12, 2))), "trans"),
        (dict(trans=np.zeros((13, 3))), "trans"),
        (dict(timestamps=np.r_[np.arange(11) * 0.1, 0.5]), "increasing"),
        (dict(timestamps=np.r_[0.0, 0.0, np.arange(2, 12) * 0.1]), "increasing"),
    ],
)
def test_validation_errors(change, match):
    m = make_motion()
    fields = dict(
        timestamps=m.timestamps,
        rotations=m.rotations,
        trans=m.trans,
        shape=m.shape,
        body_id=m.body_id,
        joint_names=m.joint_names,
        source="clip.bvh",
    )
    fields.update(change)
    with pytest.raises(PrimocapError, match=match) as e:
        Motion(**fields)
    assert "clip.bvh" in str(e.value)


def test_irregular_timestamps_allowed():
    m = make_motion(T=4)
    Motion(np.array([0.0, 0.1, 0.35, 0.4]), m.rotations, m.trans, m.shape, m.body_id, m.joint_names)


# ------------------------------------------------------------------------- corrupt files
def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def test_load_corrupt_files(tmp_path):
    good = make_motion().save(tmp_path / "good.npz")
    raw = good.read_bytes()
    cases = {
        "garbage.npz": b"this is not a zip file at all" * 4,
        "empty.npz": b"",
        "truncated.npz": raw[: len(raw) // 2],
        "tail_cut.npz": raw[:-20],
    }
    for name, data in cases.items():
        with pytest.raises(PrimocapError) as e:
            Motion.load(_write(tmp_path / name, data))
        assert name in str(e.value)


def test_load_not_a_motion(tmp_path):
    np.savez(tmp_path / "other.npz", points=np.zeros((3, 3)))
    with pytest.raises(PrimocapError, match="missing"):
        Motion.load(tmp_path / "other.npz")
    with open(tmp_path / "single.npz", "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(PrimocapError, match="single array"):
        Motion.load(tmp_path / "single.npz")
    with pytest.raises(PrimocapError, match="not found"):
        Motion.load(tmp_path / "nope.npz")


def test_load_refuses_pickled_arrays(tmp_path):
    m = make_motion()
    p = tmp_path / "pickled.npz"
    np.savez(
        p,
        timestamps=m.timestamps,
        rotations=m.rotations,
        trans=m.trans,
        shape=m.shape,
        body_model=np.array(m.body_id),
        joint_names=np.array(m.joint_names, dtype=object),
    )
    with pytest.raises(PrimocapError, match="joint_names"):
        Motion.load(p)


def _corrupt_member(src, dst, member: str, frac: float):
    """Flip 8 bytes inside one member's compressed data, keeping the zip directory intact."""
    raw = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as zf:
        info = zf.getinfo(member)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    pos = start + max(2, int(frac * info.compress_size))
    for k in range(8):
        raw[pos + k] ^= 0xFF
    dst.write_bytes(bytes(raw))
    return dst


def test_load_corrupt_member_crc(tmp_path):
    good = make_motion().save(tmp_path / "good.npz")
    p = _corrupt_member(good, tmp_path / "crc.npz", "rotations.npy", 0.5)
    with pytest.raises(PrimocapError, match="rotations"):
        Motion.load(p)


def test_load_corrupt_member_deflate(tmp_path):
    good = make_motion().save(tmp_path / "good.npz")
    for i, frac in enumerate((0.05, 0.1, 0.2, 0.3)):
        p = _corrupt_member(good, tmp_path / f"deflate{i}.npz", "rotations.npy", frac)
        with pytest.raises(PrimocapError):
            Motion.load(p)


def test_load_npz_context_manager(tmp_path):
    p = make_motion().save(tmp_path / "m.npz")
    with load_npz(p) as d:
        assert "rotations" in d and "nope" not in d
        with pytest.raises(PrimocapError, match="nope"):
            d["nope"]


# ------------------------------------------------------------------------- time
def test_slice_time():
    m = make_motion(T=30, dt=0.1, t0=2.0)
    s = m.slice_time(0.5, 1.0)
    np.testing.assert_allclose(s.timestamps, 2.0 + np.arange(5, 15) * 0.1)  # times are kept, not shifted
    np.testing.assert_array_equal(s.rotations, m.rotations[5:15])
    np.testing.assert_array_equal(s.trans, m.trans[5:15])
    np.testing.assert_array_equal(s.shape, m.shape)
    assert s.joint_names == m.joint_names and s.source == m.source
    assert m.slice_time(0.0, 100.0).num_frames == 30
    with pytest.raises(PrimocapError, match="no frames"):
        m.slice_time(10.0, 1.0)


def test_interpolate_at_original_timestamps():
    m = make_motion(T=10)
    m.timestamps = np.array([0.0, 0.1, 0.15, 0.4, 0.41, 0.5, 0.9, 1.0, 1.3, 1.31])  # irregular
    r = m.interpolate(m.timestamps)
    np.testing.assert_allclose(r.rotations, m.rotations, atol=2e-6)
    np.testing.assert_allclose(r.trans, m.trans, atol=1e-6)
    np.testing.assert_array_equal(r.timestamps, m.timestamps)
    assert r.rotations.dtype == np.float32 and r.trans.dtype == np.float32
    np.testing.assert_array_equal(r.shape, m.shape)


def test_interpolate_midpoint_is_half_angle_slerp():
    R0 = random_rotations(3)
    axes = RNG.normal(size=(3, 3))
    angles = np.array([0.3, 1.7, 2.9])  # up to nearly pi
    R1 = np.stack([R0[j] @ rodrigues(axes[j], angles[j]) for j in range(3)])
    Rmid = np.stack([R0[j] @ rodrigues(axes[j], angles[j] / 2) for j in range(3)])
    Rq = np.stack([R0[j] @ rodrigues(axes[j], angles[j] / 4) for j in range(3)])
    m = Motion([0.0, 2.0], np.stack([R0, R1]), [[0, 0, 0], [2, -4, 6]], np.zeros(6), "x", ["a", "b", "c"])
    r = m.interpolate(np.array([0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(r.rotations[1], Rq, atol=1e-5)
    np.testing.assert_allclose(r.rotations[2], Rmid, atol=1e-5)
    np.testing.assert_allclose(r.rotations[3], R1, atol=1e-5)
    np.testing.assert_allclose(r.trans[1], [0.5, -1, 1.5], atol=1e-6)
    np.testing.assert_allclose(r.trans[2], [1, -2, 3], atol=1e-6)
    # results stay rotations
    RtR = np.einsum("tjki,tjkl->tjil", r.rotations, r.rotations)
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-5)


def test_interpolate_clamps_outside_span():
    m = make_motion(T=4, dt=0.5)
    r = m.interpolate(np.array([-1.0, 10.0]))
    np.testing.assert_allclose(r.rotations[0], m.rotations[0], atol=2e-6)
    np.testing.assert_allclose(r.rotations[1], m.rotations[-1], atol=2e-6)
    np.testing.assert_allclose(r.trans, m.trans[[0, -1]], atol=1e-6)


def test_interpolate_single_frame():
    m = make_motion(T=1)
    R, t = interpolate_pose(m.timestamps, m.rotations, m.trans, np.array([0.0, 0.5, 1.0]))
    assert R.shape == (3, 4, 3, 3) and t.shape == (3, 3)
    np.testing.assert_array_equal(R, np.repeat(m.rotations, 3, 0))


# ------------------------------------------------------------------------- axis-angle
def test_axis_angle():
    m = make_motion(T=7, J=4)
    aa = m.axis_angle()
    assert aa.shape == (7, 12) and aa.dtype == np.float32
    back = axis_angle_to_rotmat(torch.as_tensor(aa.reshape(7, 4, 3), dtype=torch.float64)).numpy()
    np.testing.assert_allclose(back, m.rotations, atol=1e-5)
    assert np.linalg.norm(aa.reshape(-1, 3), axis=-1).max() <= np.pi + 1e-5
    # a known rotation: 90 degrees about +Z on joint 1
    m.rotations[0, 1] = rodrigues([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(m.axis_angle()[0, 3:6], [0, 0, np.pi / 2], atol=1e-5)


def test_nearest_times_matches_argmin():
    """Against a naive argmin (first minimum: ties go to the earlier time), inside, outside and
    between the source times, and for a single source time."""
    from primocap.data.motion import nearest_times

    rng = np.random.default_rng(0)
    src = np.sort(rng.uniform(0, 4, 40))
    query = np.concatenate([rng.uniform(-1, 5, 200), src, (src[:-1] + src[1:]) / 2])
    ref = np.array([int(np.argmin(np.abs(src - q))) for q in query])
    np.testing.assert_array_equal(nearest_times(src, query), ref)
    np.testing.assert_array_equal(nearest_times([2.0], [-1.0, 2.0, 9.0]), [0, 0, 0])

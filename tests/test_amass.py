import numpy as np
import pytest
import torch

from primocap.data.amass import AmassClip, read_amass_arrays, read_amass_npz
from primocap.errors import PrimocapError
from primocap.geometry.rotations import axis_angle_to_rotmat


def _smplh_clip(T=30, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "poses": rng.normal(size=(T, 156)) * 0.3,
        "trans": rng.normal(size=(T, 3)),
        "betas": rng.normal(size=16),
        "dmpls": rng.normal(size=(T, 8)),
        "mocap_framerate": np.array(120.0),
        "gender": np.array("male"),
    }


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def test_read_smplh_clip(tmp_path):
    a = _smplh_clip()
    path = _write(tmp_path / "01_01_poses.npz", **a)
    clip = read_amass_npz(path)
    assert isinstance(clip, AmassClip)
    assert clip.kind == "smplh" and clip.num_joints == 52 and clip.num_frames == 30
    assert clip.gender == "male" and clip.fps == 120.0 and clip.path == str(path)
    assert clip.rotations.shape == (30, 52, 3, 3) and clip.rotations.dtype == torch.float32
    expect = axis_angle_to_rotmat(torch.tensor(a["poses"]).reshape(30, 52, 3)).float()
    torch.testing.assert_close(clip.rotations, expect)
    torch.testing.assert_close(clip.trans, torch.tensor(a["trans"], dtype=torch.float32))
    torch.testing.assert_close(clip.betas, torch.tensor(a["betas"], dtype=torch.float32))
    torch.testing.assert_close(clip.timestamps, torch.arange(30, dtype=torch.float64) / 120.0)
    assert clip.duration == pytest.approx(29 / 120)
    # valid rotations
    RtR = clip.rotations.transpose(-1, -2) @ clip.rotations
    torch.testing.assert_close(RtR, torch.eye(3).expand_as(RtR), atol=1e-5, rtol=0)


def test_smplx_and_smpl_layouts(tmp_path):
    rng = np.random.default_rng(1)
    path = _write(
        tmp_path / "x.npz",
        poses=rng.normal(size=(5, 165)),
        trans=np.zeros((5, 3)),
        betas=np.zeros(16),
        mocap_frame_rate=np.array(30),
        gender=np.array(b"female"),
        surface_model_type=np.array("smplx"),
    )
    clip = read_amass_npz(path)
    assert clip.kind == "smplx" and clip.num_joints == 55 and clip.fps == 30.0 and clip.gender == "female"
    path = _write(
        tmp_path / "s.npz",
        poses=np.zeros((2, 72), np.float32),
        trans=np.zeros((2, 3), np.float32),
        betas=np.zeros(10),
        mocap_framerate=60.0,
        gender=np.array("neutral"),
    )
    clip = read_amass_npz(path)
    assert clip.kind == "smpl" and clip.num_joints == 24
    assert torch.equal(clip.rotations, torch.eye(3).expand(2, 24, 3, 3))
    raw = read_amass_arrays(path)
    assert raw["poses"].dtype == np.float64 and raw["fps"] == 60.0


@pytest.mark.parametrize(
    "change, match",
    [
        ({"poses": None}, r"missing keys \['poses'\]"),
        ({"trans": None, "gender": None}, r"missing keys \['trans', 'gender'\]"),
        ({"mocap_framerate": None}, "mocap_framerate or mocap_frame_rate"),
        ({"trans": np.zeros((29, 3))}, r"'trans' must be \(30, 3\)"),
        ({"poses": np.zeros((30, 150))}, r"'poses' must be \(T, 72 \| 156 \| 165\)"),
        ({"poses": np.zeros((0, 156)), "trans": np.zeros((0, 3))}, "no frames"),
        ({"betas": np.zeros((2, 8))}, "'betas' must be"),
        ({"mocap_framerate": np.array(0.0)}, "positive frame rate"),
        ({"mocap_framerate": np.array(-120.0)}, "positive frame rate"),
        ({"mocap_framerate": np.array(np.nan)}, "positive frame rate"),
        ({"mocap_framerate": np.array([60.0, 120.0])}, "must be a scalar"),
        ({"gender": np.array(3)}, "'gender' must be one string"),
        ({"poses": np.array(["a"] * 156 * 30).reshape(30, 156)}, "must be numeric"),
    ],
)
def test_invalid_clips(tmp_path, change, match):
    a = _smplh_clip()
    for k, v in change.items():
        if v is None:
            del a[k]
        else:
            a[k] = v
    path = _write(tmp_path / "bad.npz", **a)
    with pytest.raises(PrimocapError, match=match) as e:
        read_amass_npz(path)
    assert str(path) in str(e.value)


def test_nan_is_reported_with_frame(tmp_path):
    a = _smplh_clip()
    a["poses"][7, 40] = np.nan
    with pytest.raises(PrimocapError, match=r"'poses' has 1 NaN or infinite values \(first at frame 7\)"):
        read_amass_npz(_write(tmp_path / "nan.npz", **a))
    a = _smplh_clip()
    a["trans"][3, 1] = np.inf
    with pytest.raises(PrimocapError, match="'trans' has 1 NaN"):
        read_amass_npz(_write(tmp_path / "inf.npz", **a))


def test_missing_corrupt_and_odd_files(tmp_path):
    with pytest.raises(PrimocapError, match="AMASS file not found"):
        read_amass_npz(tmp_path / "missing.npz")
    with pytest.raises(PrimocapError, match="not a file"):
        read_amass_npz(tmp_path)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04" + b"\x00" * 50)
    with pytest.raises(PrimocapError, match="not a readable .npz"):
        read_amass_npz(junk)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(PrimocapError, match="not a readable .npz"):
        read_amass_npz(text)
    # truncated archive
    good = _write(tmp_path / "good.npz", **_smplh_clip())
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(PrimocapError, match=str(trunc)):
        read_amass_npz(trunc)
    # a single .npy array
    npy = tmp_path / "a.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(PrimocapError, match="single .npy"):
        read_amass_npz(npy)
    # an object array would need pickle: refused, not loaded
    a = _smplh_clip()
    a["gender"] = np.array({"evil": 1}, dtype=object)
    path = _write(tmp_path / "obj.npz", **a)
    with pytest.raises(PrimocapError, match="'gender' is not a plain array"):
        read_amass_npz(path)
    # AMASS shape.npz (betas and gender only)
    shape = _write(tmp_path / "shape.npz", betas=np.zeros(16), gender=np.array("male"))
    with pytest.raises(PrimocapError, match="shape.npz, not a motion clip"):
        read_amass_npz(shape)


def test_corrupt_member_crc(tmp_path):
    a = _smplh_clip()
    good = _write(tmp_path / "crc.npz", **a)
    raw = bytearray(good.read_bytes())
    # flip bytes well inside the stored (uncompressed) poses member
    i = raw.find(b"poses.npy")
    raw[i + 500 : i + 520] = bytes(20)
    good.write_bytes(bytes(raw))
    with pytest.raises(PrimocapError, match=str(good)):
        read_amass_npz(good)

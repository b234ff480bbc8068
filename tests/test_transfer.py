"""Motion transfer between body models (the path AMASS motions take to train an Anny prior)."""

import numpy as np
import pytest
import torch

from primocap.errors import PrimocapError


@pytest.fixture(scope="module")
def anny_motion(cmu_dev, anny_decimated):
    from primocap.data.bvh import read_bvh
    from primocap.data.retarget import retarget_bvh

    return retarget_bvh(read_bvh(cmu_dev / "01_03.bvh", max_frames=60), anny_decimated)


def _joints(body, m):
    R, tr, sh = m.torch()
    with torch.no_grad():
        return body(sh[None], R, tr).joints.numpy()


def test_motion_as_bvh_reproduces_the_joints(anny_motion, anny_decimated):
    from primocap.data.transfer import motion_as_bvh

    bvh = motion_as_bvh(anny_motion, anny_decimated)
    _, P = bvh.forward_kinematics()
    np.testing.assert_allclose(P, _joints(anny_decimated, anny_motion), atol=2e-4)  # metres


def test_transfer_onto_the_same_rig_is_faithful(anny_motion, anny_decimated, anny_full):
    from primocap.data.retarget import bone_direction_agreement
    from primocap.data.transfer import motion_as_bvh, transfer_motion

    out = transfer_motion(anny_motion, anny_decimated, anny_full)
    assert out.body_id == anny_full.body_id and out.num_frames == anny_motion.num_frames
    np.testing.assert_allclose(out.timestamps, anny_motion.timestamps)
    cos = bone_direction_agreement(motion_as_bvh(anny_motion, anny_decimated), out, anny_full)
    assert min(cos.values()) > 0.99, cos
    err = np.linalg.norm(_joints(anny_full, out) - _joints(anny_decimated, anny_motion), axis=-1).mean()
    assert err < 0.03, f"MPJPE {err * 1000:.1f} mm"


def test_transfer_refuses_a_motion_of_another_body(anny_motion, anny_decimated):
    from primocap.data.motion import Motion
    from primocap.data.transfer import motion_as_bvh

    other = Motion(
        anny_motion.timestamps,
        anny_motion.rotations,
        anny_motion.trans,
        anny_motion.shape,
        "smplh",
        anny_motion.joint_names,
    )
    with pytest.raises(PrimocapError, match="not on the source body"):
        motion_as_bvh(other, anny_decimated)


SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


@pytest.fixture(scope="module")
def human_smpl(tmp_path_factory, anny_decimated):
    """A fake, human-shaped SMPL model (no licensed data): its joints sit where Anny's joints with
    the same labels are (turned Y-up, as SMPL is), each regressed from one template vertex."""
    from primocap.body.smpl import JOINT_NAMES, SEMANTIC

    rng = np.random.default_rng(0)
    names = JOINT_NAMES["smpl"]
    with torch.no_grad():
        rest = anny_decimated.rest_joints(torch.zeros(1, anny_decimated.shape_dim))[0].numpy()
    by_label = {lab: rest[anny_decimated.joint_names.index(n)] for n, lab in anny_decimated.semantic.items()}
    J, V = len(names), 400
    joints = np.zeros((J, 3))
    for j, n in enumerate(names):
        p = by_label.get(SEMANTIC.get(n, ""))
        joints[j] = p if p is not None else joints[SMPL_PARENTS[j]] + [0.0, -0.08 if "hand" in n else 0.0, 0.0]
    joints = joints @ np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T  # Z-up -> Y-up
    v = np.concatenate([joints, joints[rng.integers(0, J, V - J)] + rng.normal(0, 0.03, (V - J, 3))])
    reg = np.zeros((J, V))
    reg[np.arange(J), np.arange(J)] = 1.0
    weights = np.zeros((V, J))
    weights[np.arange(V), np.concatenate([np.arange(J), rng.integers(0, J, V - J)])] = 1.0
    arrays = {
        "v_template": v,
        "f": rng.integers(0, V, (200, 3)).astype(np.uint32),
        "J_regressor": reg,
        "weights": weights,
        "kintree_table": np.stack([np.array(SMPL_PARENTS) % 2**32, np.arange(J)]).astype(np.int64),
        "shapedirs": np.zeros((V, 3, 10)),
        "posedirs": np.zeros((V, 3, 9 * (J - 1))),
    }
    path = tmp_path_factory.mktemp("smpl") / "SMPL_FAKE_HUMAN.npz"
    np.savez(path, **arrays)
    return path


def _amass_clip(path, T=40):
    rng = np.random.default_rng(1)
    poses = np.zeros((T, 72))
    t = np.linspace(0, 1, T)[:, None]
    poses[:, 3:66] = rng.normal(0, 0.25, (1, 63)) * np.sin(2 * np.pi * t)  # a smooth swing of every body joint
    poses[:, 0] = -np.pi / 2 + 0.1 * t[:, 0]  # AMASS clips are Z-up in a Y-up body: the root turns them
    trans = np.concatenate([np.linspace(0, 1, T)[:, None], np.zeros((T, 1)), np.full((T, 1), 0.9)], 1)
    np.savez(
        path, poses=poses, trans=trans, betas=np.zeros(10), mocap_framerate=np.array(60.0), gender=np.array("neutral")
    )
    return path


def test_amass_clip_transfers_onto_anny(human_smpl, anny_decimated, tmp_path):
    from primocap.body.smpl import SMPLBody
    from primocap.data.amass import amass_motion
    from primocap.data.retarget import bone_direction_agreement
    from primocap.data.transfer import motion_as_bvh, transfer_motion

    smpl = SMPLBody.from_file(human_smpl)
    m = amass_motion(_amass_clip(tmp_path / "clip_poses.npz"), smpl)
    out = transfer_motion(m, smpl, anny_decimated)
    cos = bone_direction_agreement(motion_as_bvh(m, smpl), out, anny_decimated)
    assert np.mean(list(cos.values())) > 0.99 and min(cos.values()) > 0.95, cos
    # Z up on Anny: the head is above the pelvis
    R, tr, sh = out.torch()
    with torch.no_grad():
        j = anny_decimated(sh[None], R, tr).joints.numpy()
    names = anny_decimated.joint_names
    assert (j[:, names.index("Head"), 2] - j[:, names.index("Hips"), 2] > 0.3).all()


@pytest.mark.slow
def test_data_prepare_amass_cli(human_smpl, cmu_dev, tmp_path):
    import subprocess
    import sys

    src = tmp_path / "amass"
    src.mkdir()
    _amass_clip(src / "a_poses.npz")
    _amass_clip(src / "b_poses.npz", T=30)
    (src / "01_03.bvh").write_bytes((cmu_dev / "01_03.bvh").read_bytes())
    run = lambda *a: subprocess.run(
        [sys.executable, "-m", "primocap.cli", "data", "prepare", *map(str, a)],  # noqa: E731
        capture_output=True,
        text=True,
        timeout=600,
    )
    r = run(
        src, "--out", tmp_path / "cache", "--source-body", "smpl", "--source-body-path", human_smpl, "--workers", "1"
    )
    assert r.returncode == 0, r.stderr[-2000:]
    from primocap.data.prepare import MotionCache

    c = MotionCache.load(tmp_path / "cache")
    names = sorted(x["name"] for x in c.clips)
    assert names == ["01_03.bvh", "a_poses.npz", "b_poses.npz"]
    amass = [x for x in c.clips if x["name"].endswith(".npz")]
    assert all("AMASS" in x["licence"] and x["frames"] in (30, 40) and x["fps"] == pytest.approx(60.0) for x in amass)
    # without the source body, an npz source is refused with the fix
    r = run(src / "a_poses.npz", "--out", tmp_path / "cache2")
    assert r.returncode != 0 and "--source-body" in r.stderr and not (tmp_path / "cache2").exists()

"""Retargeting BVH skeletons onto Anny: built-in maps, automatic matching, user maps, bone agreement, ground."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from bvh_samples import THREE_JOINT_BVH

from primocap.data import jointmaps
from primocap.data.bvh import parse_bvh_text, read_bvh
from primocap.data.retarget import (
    bone_direction_agreement,
    detect_units,
    ground_offset,
    retarget_bvh,
)
from primocap.errors import PrimocapError

MAX_FRAMES = 600

CMU_CLIPS = {"01_01.bvh": "cmu", "01_03.bvh": "cmu", "Boxing_Toes.bvh": "boxing"}


def check_agreement(bvh, motion, body, mean_min=0.95, each_min=0.9):
    """Bone directions agree, except the pelvis' offsets to the hip sockets and the lower back: the
    pelvis follows the hip axis and the trunk (the same convention from every skeleton), so those
    short offsets, which say where a skeleton puts its joints, keep the target's own geometry;
    the hip axis itself must agree."""
    ag = bone_direction_agreement(bvh, motion, body)
    pelvis = next(n for n, lab in body.semantic.items() if lab == "pelvis")
    ag = {k: v for k, v in ag.items() if not k.startswith(f"{pelvis}->")}
    check_hip_axis(bvh, motion, body)
    assert len(ag) >= 13, ag  # spine, neck, both arms and legs
    vals = np.array(list(ag.values()))
    worst = min(ag, key=ag.get)
    assert vals.mean() > mean_min, ag
    assert vals.min() > each_min, f"{worst}: {ag[worst]:.3f}"
    return ag


def check_hip_axis(bvh, motion, body, min_cos=0.97):
    """The posed body's hip axis (right -> left thigh joint) follows the source's."""
    from primocap.data.retarget import source_and_target_joints

    P, J, src = source_and_target_joints(bvh, motion, body)
    tgt = {lab: body.joint_names.index(n) for n, lab in body.semantic.items()}
    a = J[:, tgt["l_thigh"]] - J[:, tgt["r_thigh"]]
    b = P[:, src["l_thigh"]] - P[:, src["r_thigh"]]
    cos = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    assert cos.mean() > min_cos, cos.mean()


def check_motion(bvh, motion, body):
    F = bvh.num_frames - motion.meta["retarget"].calibration_frames  # the calibration pose left out
    assert motion.num_frames == F
    np.testing.assert_allclose(motion.timestamps, bvh.timestamps[:F])
    assert motion.body_id == body.body_id and motion.joint_names == body.joint_names
    assert motion.rotations.shape == (F, body.num_joints, 3, 3)
    R = motion.rotations.astype(np.float64)
    np.testing.assert_allclose(np.einsum("...ki,...kl->...il", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-4)
    assert np.isfinite(motion.trans).all() and np.isfinite(motion.shape).all()


TRUNK = ("spine_low", "spine_mid", "chest", "neck", "neck_upper", "head", "l_collar", "r_collar")


def check_trunk_untwisted(motion, body, max_deg=100.0):
    """No spine, neck, head or collar joint turns past ``max_deg`` from its rest pose relative
    to its parent. Bone directions alone cannot see a chest turned half-way round with the arms
    turned back (the head then faces backwards), as CMU's boxing skeleton, whose collars sit at
    the neck, could give (173 degrees at the chest with the full-resolution body) before the
    retargeting looked further down those branches; 01_03's collar reached 159 degrees."""
    R = motion.rotations.astype(np.float64)
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))  # (F, J)
    trunk = [j for j, n in enumerate(body.joint_names) if body.semantic.get(n) in TRUNK]
    assert len(trunk) >= 5
    worst = max(trunk, key=lambda j: ang[:, j].max())
    assert ang[:, worst].max() < max_deg, f"{body.joint_names[worst]} turns {ang[:, worst].max():.0f} degrees"


def check_ground_and_height(body, motion):
    rep = motion.meta["retarget"]
    assert 1.5 < rep.height_m < 2.0, rep.height_m
    # the robust lowest point (what retargeting zeroes) and the strict lowest point over the clip
    assert abs(ground_offset(body, motion)) < 1e-3
    lowest = ground_offset(body, motion, max_frames=motion.num_frames, percentile=0.0)
    assert abs(lowest) < 0.03, lowest
    # and the body stands: its lowest point is a foot or toe most of the time
    R, tr, sh = motion.torch()
    step = max(1, motion.num_frames // 40)
    with torch.no_grad():
        out = body(sh[None], R[::step], tr[::step])
    head = body.joint_names.index("Head")
    assert float(out.joints[:, head, 2].median()) > 1.2


# ------------------------------------------------------------------------- real clips
@pytest.mark.parametrize("clip", sorted(CMU_CLIPS))
def test_retarget_cmu_dev(cmu_dev, anny_decimated, clip):
    body = anny_decimated
    bvh = read_bvh(cmu_dev / clip, max_frames=MAX_FRAMES)
    m = retarget_bvh(bvh, body)
    rep = m.meta["retarget"]
    assert rep.map_name == CMU_CLIPS[clip]
    assert rep.up_axis == "+Y"
    assert rep.units == ("cmu" if clip.startswith("01_") else "cm")
    check_motion(bvh, m, body)
    ag = check_agreement(bvh, m, body)
    if rep.map_name == "cmu":  # one-to-one with Anny's cmu_mb rig (but its passive joints: mid spine, upper neck)
        assert min(ag.values()) > 0.98
    check_trunk_untwisted(m, body)
    check_ground_and_height(body, m)


def test_boxing_chest_untwisted_whole_clip(cmu_dev, anny_decimated):
    """The whole clip (the rest alignment is fitted over it). Before the collars at the neck
    were looked past, the chest's twist was arbitrary (a Kabsch fit on collinear vectors): 173
    degrees with the full-resolution body of the benchmark, within bounds by chance with this
    one; the synthetic test below is the guard that fails without the fix."""
    bvh = read_bvh(cmu_dev / "Boxing_Toes.bvh")
    check_trunk_untwisted(retarget_bvh(bvh, anny_decimated), anny_decimated)


def test_chest_twist_follows_the_source_with_collars_at_the_neck(boxing_text, anny_decimated):
    """Boxing_Toes' skeleton (collars at the neck: the vectors from the chest to its children are
    collinear) in its rest pose with the chest turned 0..60 degrees about the vertical: the
    retargeted chest turns as much relative to the pelvis, and the head follows."""
    header = boxing_text[: boxing_text.index("MOTION")]
    names = re.findall(r"^\s*(?:ROOT|JOINT)\s+(\S+)", header, flags=re.M)
    counts = [int(c) for c in re.findall(r"CHANNELS\s+(\d+)", header)]
    assert counts[0] == 6 and set(counts[1:]) == {3}  # root: position + ZXY rotation, the rest: ZXY rotation
    F = 31
    yaw = np.linspace(0.0, 60.0, F)
    motion = np.zeros((F, sum(counts)))
    motion[:, 1] = 92.0  # hips height (cm)
    chest = names.index("Chest")
    motion[:, 6 + 3 * (chest - 1) + 2] = yaw  # Chest Yrotation (Y is up in the file)
    text = (
        header
        + f"MOTION\nFrames: {F}\nFrame Time: 0.033333\n"
        + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in motion)
        + "\n"
    )
    body = anny_decimated
    m = retarget_bvh(parse_bvh_text(text, "collars_at_neck.bvh"), body)
    R, tr, sh = m.torch()
    with torch.no_grad():
        W = body(sh[None], R, tr).world_rotations.double()
    inv = {v: k for k, v in body.semantic.items()}
    pelvis, chest_t, head = (body.joint_names.index(inv[lab]) for lab in ("pelvis", "chest", "head"))
    for j in (chest_t, head):
        rel = W[:, pelvis].transpose(-1, -2) @ W[:, j]
        twist = torch.rad2deg(
            torch.atan2(rel[:, 1, 0] - rel[:, 0, 1], rel[:, 0, 0] + rel[:, 1, 1])
        )  # about the vertical
        np.testing.assert_allclose(twist.numpy(), yaw, atol=8.0, err_msg=body.joint_names[j])


def test_retarget_bandai(bandai_files, anny_decimated):
    body = anny_decimated
    assert len(bandai_files) >= 3 and any("dataset-2" in n for n in bandai_files)
    for name, path in bandai_files.items():
        bvh = read_bvh(path, max_frames=MAX_FRAMES)
        m = retarget_bvh(bvh, body, licence="CC-BY-NC-4.0")
        rep = m.meta["retarget"]
        assert rep.map_name == "bandai", name
        assert rep.units == "cm" and rep.up_axis == "+Y"
        assert m.licence == "CC-BY-NC-4.0"
        check_motion(bvh, m, body)
        check_agreement(bvh, m, body)
        check_trunk_untwisted(m, body)
        check_ground_and_height(body, m)


def test_calibration_frame_is_left_out(cmu_dev, anny_decimated):
    """CMU's BVH conversions begin with the skeleton's rest pose, one frame before the motion and
    far from it (01_01's first pose turns a joint by 136 degrees in 1/120 s): it is left out,
    the motion starting at time 0 with the next frame, as if the file had not held it."""
    bvh = read_bvh(cmu_dev / "01_01.bvh", max_frames=40)
    assert bvh.calibration_frames() == 1
    with pytest.warns(UserWarning, match="calibration pose"):
        m = retarget_bvh(bvh, anny_decimated)
    ref = retarget_bvh(bvh.without_first(1), anny_decimated)
    assert m.meta["retarget"].calibration_frames == 1 and ref.meta["retarget"].calibration_frames == 0
    assert m.num_frames == 39 and m.timestamps[0] == 0.0
    np.testing.assert_allclose(m.rotations, ref.rotations, atol=1e-6)
    np.testing.assert_allclose(m.trans, ref.trans, atol=1e-6)
    kept = retarget_bvh(bvh, anny_decimated, drop_calibration=False)
    assert kept.num_frames == 40 and kept.meta["retarget"].calibration_frames == 0
    check_agreement(bvh, m, anny_decimated)


def test_ground_false_keeps_height(cmu_dev, anny_decimated):
    bvh = read_bvh(cmu_dev / "01_01.bvh", max_frames=120)
    a = retarget_bvh(bvh, anny_decimated)
    b = retarget_bvh(bvh, anny_decimated, ground=False)
    np.testing.assert_allclose(b.rotations, a.rotations)
    dz = b.trans[:, 2] - a.trans[:, 2]
    np.testing.assert_allclose(dz, dz[0], atol=1e-5)
    np.testing.assert_allclose(b.trans[:, :2], a.trans[:, :2])
    assert ground_offset(anny_decimated, b) == pytest.approx(dz[0], abs=1e-4)


def test_retarget_with_given_shape(cmu_dev, anny_decimated):
    bvh = read_bvh(cmu_dev / "01_01.bvh", max_frames=60)
    shape = torch.tensor([0.2, 0.0, 0.1, -0.1, 0.3, 0.0])
    m = retarget_bvh(bvh, anny_decimated, shape=shape)
    np.testing.assert_allclose(m.shape, shape.numpy())
    check_agreement(bvh, m, anny_decimated)


def test_units_override_and_errors(cmu_dev, anny_decimated):
    bvh = read_bvh(cmu_dev / "Boxing_Toes.bvh", max_frames=30)
    m = retarget_bvh(bvh, anny_decimated, units="cm", up="+Y")
    assert m.meta["retarget"].units == "cm" and m.meta["retarget"].scale_to_m == 0.01
    with pytest.raises(PrimocapError, match="unit"):
        retarget_bvh(bvh, anny_decimated, units="furlong")
    with pytest.raises(PrimocapError, match="--up"):
        retarget_bvh(bvh, anny_decimated, up="Y")
    with pytest.raises(PrimocapError, match="units"):
        detect_units(1e6)
    assert detect_units(0.85) == "m" and detect_units(85) == "cm" and detect_units(850) == "mm"


# ------------------------------------------------------------------------- renamed skeletons
def _sided(table, left, right):
    out = {}
    for part, pattern in table.items():
        out["Left" + part] = pattern.format(left)
        out["Right" + part] = pattern.format(right)
    return out


#: Boxing_Toes joint names: Hips, Ab, Chest, Neck, Head, {Left,Right}{Collar,Shoulder,Elbow,Wrist,Hip,Knee,Ankle,Toes}
RENAMES = {
    "mixamo": {
        "Hips": "mixamorig:Hips",
        "Ab": "mixamorig:Spine",
        "Chest": "mixamorig:Spine2",
        "Neck": "mixamorig:Neck",
        "Head": "mixamorig:Head",
        **_sided(
            {
                "Collar": "mixamorig:{}Shoulder",
                "Shoulder": "mixamorig:{}Arm",
                "Elbow": "mixamorig:{}ForeArm",
                "Wrist": "mixamorig:{}Hand",
                "Hip": "mixamorig:{}UpLeg",
                "Knee": "mixamorig:{}Leg",
                "Ankle": "mixamorig:{}Foot",
                "Toes": "mixamorig:{}ToeBase",
            },
            "Left",
            "Right",
        ),
    },
    "cmu-daz": {
        "Hips": "hip",
        "Ab": "abdomen",
        "Chest": "chest",
        "Neck": "neck",
        "Head": "head",
        **_sided(
            {
                "Collar": "{}Collar",
                "Shoulder": "{}Shldr",
                "Elbow": "{}ForeArm",
                "Wrist": "{}Hand",
                "Hip": "{}Thigh",
                "Knee": "{}Shin",
                "Ankle": "{}Foot",
                "Toes": "{}Toe",
            },
            "l",
            "r",
        ),
    },
    "asf": {
        "Hips": "hips",
        "Ab": "lowerback",
        "Chest": "thorax",
        "Neck": "lowerneck",
        "Head": "head",
        **_sided(
            {
                "Collar": "{}clavicle",
                "Shoulder": "{}humerus",
                "Elbow": "{}radius",
                "Wrist": "{}wrist",
                "Hip": "{}femur",
                "Knee": "{}tibia",
                "Ankle": "{}foot",
                "Toes": "{}toes",
            },
            "l",
            "r",
        ),
    },
    "xsens": {
        "Hips": "Pelvis",
        "Ab": "L5",
        "Chest": "T8",
        "Neck": "Neck",
        "Head": "Head",
        **_sided(
            {
                "Collar": "{}Shoulder",
                "Shoulder": "{}UpperArm",
                "Elbow": "{}ForeArm",
                "Wrist": "{}Hand",
                "Hip": "{}UpperLeg",
                "Knee": "{}LowerLeg",
                "Ankle": "{}Foot",
                "Toes": "{}Toe",
            },
            "Left",
            "Right",
        ),
    },
}
EXPECTED_MAP = {"mixamo": "mixamo", "cmu-daz": "cmu-daz", "asf": "auto", "xsens": "auto"}
BOXING_LABELS = jointmaps.BUILTIN_MAPS["boxing"]


@pytest.fixture(scope="module")
def boxing_text(cmu_dev) -> str:
    return (cmu_dev / "Boxing_Toes.bvh").read_text()


def renamed(text: str, table: dict[str, str]) -> str:
    return re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + table[m.group(2)], text, flags=re.M)


@pytest.mark.parametrize("style", sorted(RENAMES))
def test_renamed_skeleton(boxing_text, anny_decimated, style):
    table = RENAMES[style]
    bvh = parse_bvh_text(renamed(boxing_text, table), f"<{style}>", max_frames=300)
    assert set(bvh.names) == set(table.values())
    m = retarget_bvh(bvh, anny_decimated)
    rep = m.meta["retarget"]
    assert rep.map_name == EXPECTED_MAP[style]
    # every renamed joint got the label of the original Boxing_Toes joint
    expected = {table[src]: lab for src, lab in BOXING_LABELS.items()}
    assert rep.mapping == expected
    if rep.map_name == "auto":
        assert len(rep.log) == len(expected)
    check_agreement(bvh, m, anny_decimated)
    assert 1.5 < rep.height_m < 2.0


def test_named_builtin_map(boxing_text, anny_decimated):
    bvh = parse_bvh_text(renamed(boxing_text, RENAMES["mixamo"]), "<mixamo>", max_frames=60)
    m = retarget_bvh(bvh, anny_decimated, joint_map="mixamo")
    assert m.meta["retarget"].map_name == "mixamo"
    with pytest.raises(PrimocapError, match="does not fit"):
        retarget_bvh(bvh, anny_decimated, joint_map="bandai")


def test_unmatched_skeleton_errors(anny_decimated):
    bvh = parse_bvh_text(THREE_JOINT_BVH, "<chain>")
    with pytest.raises(PrimocapError) as e:
        retarget_bvh(bvh, anny_decimated)
    msg = str(e.value)
    for name in ("Base", "Middle", "Tip"):  # the joints found
        assert name in msg
    for map_name in jointmaps.BUILTIN_MAPS:  # the maps tried
        assert map_name in msg
    assert "pelvis" in msg and "--joint-map" in msg


# ------------------------------------------------------------------------- user map files
def test_user_map_file(tmp_path, boxing_text, anny_decimated):
    bvh = parse_bvh_text(boxing_text, "Boxing_Toes.bvh", max_frames=200)
    # semantic labels and Anny joint names may be mixed
    user = {
        "Hips": "Hips",
        "Ab": "spine_low",
        "Chest": "Spine1",
        "Neck": "neck",
        "Head": "Head",
        "LeftCollar": "l_collar",
        "LeftShoulder": "LeftArm",
        "LeftElbow": "l_forearm",
        "LeftWrist": "LeftHand",
        "RightCollar": "RightShoulder",
        "RightShoulder": "r_upperarm",
        "RightElbow": "RightForeArm",
        "RightWrist": "r_hand",
        "LeftHip": "l_thigh",
        "LeftKnee": "LeftLeg",
        "LeftAnkle": "l_foot",
        "LeftToes": "LeftToeBase",
        "RightHip": "RightUpLeg",
        "RightKnee": "r_shin",
        "RightAnkle": "RightFoot",
        "RightToes": "r_toe",
    }
    path = tmp_path / "map.json"
    path.write_text(json.dumps(user))
    m = retarget_bvh(bvh, anny_decimated, joint_map=path)
    rep = m.meta["retarget"]
    assert rep.map_name == f"file:{path}"
    assert rep.mapping == BOXING_LABELS
    ref = retarget_bvh(bvh, anny_decimated)
    np.testing.assert_allclose(m.rotations, ref.rotations, atol=1e-6)
    check_agreement(bvh, m, anny_decimated)


@pytest.mark.parametrize(
    "content, match",
    [
        ("{not json", "not valid JSON"),
        ('["Hips", "pelvis"]', "JSON object"),
        ('{"Hips": 3}', "JSON object"),
        ('{"NoSuchJoint": "pelvis"}', "lacks"),
        ('{"Hips": "belly_button"}', "neither a semantic label"),
        ('{"Hips": "pelvis", "Head": "head"}', "lacks required labels"),
    ],
)
def test_bad_user_map_file(tmp_path, boxing_text, anny_decimated, content, match):
    bvh = parse_bvh_text(boxing_text, "Boxing_Toes.bvh", max_frames=10)
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(PrimocapError, match=match) as e:
        retarget_bvh(bvh, anny_decimated, joint_map=path)
    assert str(path) in str(e.value)


def test_missing_user_map_file(tmp_path, boxing_text, anny_decimated):
    bvh = parse_bvh_text(boxing_text, "Boxing_Toes.bvh", max_frames=10)
    with pytest.raises(PrimocapError, match="not found"):
        retarget_bvh(bvh, anny_decimated, joint_map=tmp_path / "nope.json")


# ------------------------------------------------------------------------- joint-name helpers
@pytest.mark.parametrize(
    "name, side",
    [
        ("LeftArm", "l"),
        ("RightUpLeg", "r"),
        ("lfemur", "l"),
        ("rShldr", "r"),
        ("UpperArm_L", "l"),
        ("Hand_R", "r"),
        ("mixamorig:LeftHand", "l"),
        ("Bip01 L Thigh", "l"),
        ("Bip01 R Calf", "r"),
        ("L_Hip", "l"),
        ("R_Ankle", "r"),
        ("thigh.L", "l"),
        ("hand.R", "r"),
        ("upperarm_l", "l"),
        ("clavicle_r", "r"),
        ("LHipJoint", "l"),
        ("RThumb", "r"),
        ("lclavicle", "l"),
        ("rtibia", "r"),
        ("right_wrist", "r"),
        ("LeftToe", "l"),
        ("RIGHTHAND", "r"),
        ("Spine", None),
        ("LowerBack", None),
        ("lowerback", None),
        ("lowerneck", None),
        ("Neck1", None),
        ("Hips", None),
        ("Head", None),
        ("L5", None),
        ("T8", None),
        ("Ribs", None),
        ("Root", None),
        ("Chest", None),
        ("joint_Root", None),
        ("Reference", None),
    ],
)
def test_side_of(name, side):
    assert jointmaps.side_of(name) == side


def test_strip_namespace():
    assert jointmaps.strip_namespace("mixamorig:LeftArm") == "LeftArm"
    assert jointmaps.strip_namespace("Armature|Hips") == "Hips"
    assert jointmaps.strip_namespace("Hips") == "Hips"


def test_builtin_maps_use_known_labels():
    for name, table in jointmaps.BUILTIN_MAPS.items():
        assert set(table.values()) <= set(jointmaps.SEMANTIC_LABELS), name
        assert not jointmaps.missing_required(table), name


def test_choose_builtin_map():
    assert jointmaps.choose_builtin_map(list(jointmaps.BUILTIN_MAPS["bandai"]))[0] == "bandai"
    assert jointmaps.choose_builtin_map(["a", "b"]) == (None, {})


def _pelvis_tilt_deg(motion) -> np.ndarray:
    """(F,) angle between the pelvis' up axis and the vertical."""
    return np.degrees(np.arccos(np.clip(motion.rotations[:, 0, 2, 2].astype(np.float64), -1, 1)))


def test_pelvis_convention_is_the_same_from_every_skeleton(cmu_dev, bandai_files, anny_decimated):
    """A person standing (each clip's first frame) gets a near-upright pelvis whichever skeleton
    the clip comes from, and the joints only some skeletons have are never driven. Fitting the
    pelvis to the vectors to its own children tilted it 40 degrees one way for CMU's ASF skeleton
    and 22 degrees the other for Bandai Namco's, the lower back and thighs compensating."""
    body = anny_decimated
    passive = [j for j, n in enumerate(body.joint_names) if body.semantic.get(n) in body.passive_labels]
    assert len(passive) == 4
    clips = [cmu_dev / c for c in CMU_CLIPS] + [p for n, p in bandai_files.items() if n.startswith("dataset-1")]
    for path in clips:
        m = retarget_bvh(read_bvh(path, max_frames=30), body)
        assert _pelvis_tilt_deg(m)[0] < 15, (path.name, _pelvis_tilt_deg(m)[0])
        np.testing.assert_allclose(
            m.rotations[:, passive], np.broadcast_to(np.eye(3), m.rotations[:, passive].shape), atol=1e-5
        )

"""Exports: BVH round trip through the importer, and glTF skinning equal to the body's LBS."""

import json
import struct

import numpy as np
import pytest
import torch
from procs import run_group

from primocap.data.export import export_motion
from primocap.data.motion import Motion
from primocap.errors import PrimocapError


@pytest.fixture(scope="module")
def motion(anny_full):
    g = torch.Generator().manual_seed(0)
    T, J = 12, anny_full.num_joints
    import roma

    aa = torch.randn(T, J, 3, generator=g) * 0.25
    for name in ("LHipJoint", "RHipJoint", "Spine", "Neck1"):  # passive joints: retargeting never drives them
        aa[:, anny_full.joint_names.index(name)] = 0
    R = roma.rotvec_to_rotmat(aa).numpy()
    trans = np.cumsum(np.full((T, 3), 0.02, np.float32), 0)
    shape = np.array([0.1, -0.2, 0.0, 0.3, 0.2, 0.0], np.float32)
    return Motion(np.arange(T) / 30.0, R, trans, shape, anny_full.body_id, anny_full.joint_names, "test", "test")


def test_bvh_round_trip(motion, anny_full, tmp_path):
    from primocap.data.bvh import read_bvh
    from primocap.data.retarget import retarget_bvh

    out = export_motion(motion, anny_full, "bvh", tmp_path / "m.bvh")
    back = retarget_bvh(read_bvh(out), anny_full, shape=torch.as_tensor(motion.shape), ground=False)
    assert back.meta["retarget"].map_name == "cmu"
    with torch.no_grad():
        a = anny_full(
            torch.as_tensor(motion.shape)[None], *[torch.as_tensor(x) for x in (motion.rotations, motion.trans)]
        ).joints
        b = anny_full(
            torch.as_tensor(back.shape)[None], *[torch.as_tensor(x) for x in (back.rotations, back.trans)]
        ).joints
    # per-bone alignments are refitted on the clip and the pelvis follows the hip axis and the
    # trunk: random poses on every joint leave ~3 mm
    assert float((a - b).norm(dim=-1).mean()) < 4e-3


def _read_glb(path):
    data = path.read_bytes()
    magic, version, total = struct.unpack("<III", data[:12])
    assert magic == 0x46546C67 and version == 2 and total == len(data)
    jlen = struct.unpack("<I", data[12:16])[0]
    gltf = json.loads(data[20 : 20 + jlen])
    blen = struct.unpack("<I", data[20 + jlen : 24 + jlen])[0]
    binary = data[28 + jlen : 28 + jlen + blen]
    dt = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}
    ncomp = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}

    def acc(i):
        a = gltf["accessors"][i]
        v = gltf["bufferViews"][a["bufferView"]]
        arr = np.frombuffer(binary, dt[a["componentType"]], a["count"] * ncomp[a["type"]], v["byteOffset"])
        return arr.reshape(a["count"], -1) if ncomp[a["type"]] > 1 else arr

    return gltf, acc


def test_glb_skinning_matches_body(motion, anny_full, tmp_path):
    from scipy.spatial.transform import Rotation

    out = export_motion(motion, anny_full, "glb", tmp_path / "m.glb")
    gltf, acc = _read_glb(out)
    prim = gltf["meshes"][0]["primitives"][0]
    V = acc(prim["attributes"]["POSITION"]).astype(np.float64)
    groups = sorted(k for k in prim["attributes"] if k.startswith("JOINTS_"))
    Jidx = np.concatenate([acc(prim["attributes"][k]) for k in groups], 1).astype(int)
    W = np.concatenate([acc(prim["attributes"][k.replace("JOINTS", "WEIGHTS")]) for k in groups], 1).astype(np.float64)
    skin = gltf["skins"][0]
    ibm = acc(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    nodes = gltf["nodes"]
    anim = gltf["animations"][0]
    frame = 7
    local = {}
    for ch in anim["channels"]:
        out_v = acc(anim["samplers"][ch["sampler"]]["output"])[frame]
        local.setdefault(ch["target"]["node"], {})[ch["target"]["path"]] = out_v
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}

    def world(i):
        n = nodes[i]
        M = np.eye(4)
        t = local.get(i, {}).get("translation", n.get("translation", [0, 0, 0]))
        q = local.get(i, {}).get("rotation", n.get("rotation", [0, 0, 0, 1]))
        M[:3, :3] = Rotation.from_quat(q).as_matrix()
        M[:3, 3] = t
        return M if i not in parent else world(parent[i]) @ M

    root_up = world(0)
    mats = np.stack([np.linalg.inv(root_up) @ world(j) @ ibm[k] for k, j in enumerate(skin["joints"])])
    Vh = np.concatenate([V, np.ones((len(V), 1))], 1)
    skinned = np.einsum("vk,vkij,vj->vi", W, mats[Jidx], Vh)[:, :3]
    with torch.no_grad():
        ref = (
            anny_full(
                torch.as_tensor(motion.shape)[None],
                torch.as_tensor(motion.rotations[frame : frame + 1]),
                torch.as_tensor(motion.trans[frame : frame + 1]),
            )
            .vertices[0]
            .double()
            .numpy()
        )
    assert np.abs(skinned - ref).max() < 2e-3


def test_export_refuses_overwrite_and_bad_format(motion, anny_full, tmp_path):
    p = tmp_path / "x.glb"
    p.write_text("mine")
    with pytest.raises(PrimocapError, match="--force"):
        export_motion(motion, anny_full, "glb", p)
    assert p.read_text() == "mine"
    with pytest.raises(PrimocapError, match="format"):
        export_motion(motion, anny_full, "fbx", tmp_path / "y")


def test_npz_amass_and_ply(motion, anny_full, tmp_path):
    out = export_motion(motion, anny_full, "npz-amass", tmp_path / "a.npz")
    with np.load(out, allow_pickle=False) as d:
        assert d["poses"].shape == (motion.num_frames, 3 * anny_full.num_joints)
        assert d["trans"].shape == (motion.num_frames, 3)
    folder = export_motion(motion, anny_full, "ply", tmp_path / "plys")
    assert len(list(folder.glob("*.ply"))) == motion.num_frames


BLENDER_SCRIPT = r"""
import sys, json, bpy
glb, bvh, out = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=glb)
arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
acts = [a for a in bpy.data.actions]
res = {"glb_armatures": len(arms), "glb_bones": len(arms[0].data.bones) if arms else 0,
       "glb_mesh_vertices": len(meshes[0].data.vertices) if meshes else 0,
       "glb_skinned": bool(meshes and any(m.type == "ARMATURE" for m in meshes[0].modifiers)),
       "glb_action_frames": list(acts[0].frame_range) if acts else None, "fps": bpy.context.scene.render.fps}
bpy.ops.wm.read_factory_settings(use_empty=True)
import builtins  # Debian's Blender 3.4 BVH importer opens files with mode 'rU', gone in Python 3.11
_open = builtins.open
builtins.open = lambda f, mode="r", *a, **k: _open(f, mode.replace("U", ""), *a, **k)
bpy.ops.import_anim.bvh(filepath=bvh)
arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
res["bvh_bones"] = len(arms[0].data.bones) if arms else 0
res["bvh_action_frames"] = list(bpy.data.actions[0].frame_range) if bpy.data.actions else None
open(out, "w").write(json.dumps(res))
"""


def _blender_missing() -> str | None:
    """Why Blender cannot run the import check here (None: it can): not installed, or its
    Python lacks numpy, which its glTF importer needs."""
    import shutil

    if shutil.which("blender") is None:
        return "blender not installed (apt-get install blender)"
    cmd = ["blender", "-b", "--factory-startup", "--python-exit-code", "3", "--python-expr", "import numpy"]
    r, tail = run_group(cmd, timeout=120)
    if r is None:
        return f"Blender did not start in 120 s; output tails: {tail}"
    if r.returncode == 3:
        return "Blender's Python has no numpy, which its glTF importer needs (apt-get install python3-numpy)"
    return None


@pytest.mark.slow
def test_blender_imports_glb_and_bvh(motion, anny_full, tmp_path):
    """Blender (headless) opens the animated GLB (armature, skinned mesh, action) and the BVH."""
    if (why := _blender_missing()) is not None:
        pytest.skip(why)

    glb = export_motion(motion, anny_full, "glb", tmp_path / "m.glb")
    bvh = export_motion(motion, anny_full, "bvh", tmp_path / "m.bvh")
    script = tmp_path / "check.py"
    script.write_text(BLENDER_SCRIPT)
    out = tmp_path / "res.json"
    r, tail = run_group(
        ["blender", "-b", "--factory-startup", "--python", str(script), "--", str(glb), str(bvh), str(out)], timeout=300
    )
    assert r is not None, f"Blender ran past 300 s; output tails: {tail}"
    assert out.exists(), r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["glb_armatures"] == 1 and res["glb_bones"] == anny_full.num_joints, res
    assert res["glb_mesh_vertices"] > 0 and res["glb_skinned"], res
    a, b = res["glb_action_frames"]  # Blender resamples the glTF animation at its scene rate
    assert (b - a) / res["fps"] == pytest.approx(motion.timestamps[-1] - motion.timestamps[0], abs=1.5 / res["fps"]), (
        res
    )
    assert res["bvh_bones"] == anny_full.num_joints and res["bvh_action_frames"] is not None, res

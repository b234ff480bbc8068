"""Animated binary glTF (.glb) of a captured motion: a skinned mesh that Blender and browsers play.

The skeleton is the body's rig: one node per joint, placed at its rest head with identity
rest rotation, so that a node's local rotation is exactly primocap's local joint rotation and
its local translation the constant rest offset; the root node's translation is animated.
Inverse bind matrices translate by minus the rest heads, which makes glTF's skinning equal to
the body's linear blend skinning. A parent node turns primocap's Z-up world into glTF's Y-up.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from primocap.io.atomic import atomic_path

_FLOAT, _UINT, _USHORT = 5126, 5125, 5123


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(*R.shape[:-2], 4).astype(np.float32)


class _Builder:
    def __init__(self):
        self.bin = bytearray()
        self.views, self.accessors = [], []

    def add(self, arr: np.ndarray, ctype: int, atype: str, target: int | None = None, minmax: bool = False) -> int:
        while len(self.bin) % 4:
            self.bin.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        view = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if target:
            view["target"] = target
        self.bin += data
        self.views.append(view)
        count = arr.shape[0]
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": int(count), "type": atype}
        if minmax:
            flat = arr.reshape(count, -1)
            acc["min"] = [float(x) for x in flat.min(0)]
            acc["max"] = [float(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(
    path: str | Path,
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    joint_names: list[str],
    parents: list[int],
    rest_joints: np.ndarray,
    skin_indices: np.ndarray,
    skin_weights: np.ndarray,
    timestamps: np.ndarray,
    rotations: np.ndarray,
    root_positions: np.ndarray,
    force: bool = True,
) -> Path:
    """Write a skinned, animated GLB.

    Args:
        rest_vertices: (V, 3) shaped rest mesh, metres, Z up; faces (F, 3).
        joint_names, parents: the rig (parents before children); rest_joints (J, 3) rest heads.
        skin_indices, skin_weights: (V, K) joint influences (K padded to a multiple of 4).
        timestamps: (T,) seconds; rotations (T, J, 3, 3) local rotations; root_positions (T, 3)
            world position of the root joint.
    """
    J = len(joint_names)
    K = skin_indices.shape[1]
    pad = (-K) % 4
    if pad:
        skin_indices = np.concatenate([skin_indices, np.zeros((len(skin_indices), pad), skin_indices.dtype)], 1)
        skin_weights = np.concatenate([skin_weights, np.zeros((len(skin_weights), pad), skin_weights.dtype)], 1)
    b = _Builder()
    pos = b.add(rest_vertices.astype(np.float32), _FLOAT, "VEC3", 34962, minmax=True)
    idx = b.add(faces.astype(np.uint32).reshape(-1), _UINT, "SCALAR", 34963)
    attrs = {"POSITION": pos}
    for g in range(skin_indices.shape[1] // 4):
        attrs[f"JOINTS_{g}"] = b.add(skin_indices[:, 4 * g : 4 * g + 4].astype(np.uint16), _USHORT, "VEC4", 34962)
        attrs[f"WEIGHTS_{g}"] = b.add(skin_weights[:, 4 * g : 4 * g + 4].astype(np.float32), _FLOAT, "VEC4", 34962)
    ibm = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    ibm[:, :3, 3] = -rest_joints
    ibm_acc = b.add(ibm.transpose(0, 2, 1).reshape(J, 16), _FLOAT, "MAT4")  # column-major
    # nodes: 0 = Z-up -> Y-up, 1 = mesh, 2.. = joints
    nodes = [
        {"name": "primocap", "rotation": [-0.70710678, 0.0, 0.0, 0.70710678], "children": [1, 2]},
        {"name": "body", "mesh": 0, "skin": 0},
    ]
    for j, (name, p) in enumerate(zip(joint_names, parents)):
        off = rest_joints[j] - (rest_joints[p] if p >= 0 else 0.0)
        nodes.append({"name": name, "translation": [float(x) for x in off]})
    for j, p in enumerate(parents):
        if p >= 0:
            nodes[2 + p].setdefault("children", []).append(2 + j)
    t = (np.asarray(timestamps, np.float64) - timestamps[0]).astype(np.float32)
    t_acc = b.add(t, _FLOAT, "SCALAR", minmax=True)
    q = _quat_xyzw(rotations)  # (T, J, 4)
    samplers, channels = [], []
    for j in range(J):
        out = b.add(np.ascontiguousarray(q[:, j]), _FLOAT, "VEC4")
        samplers.append({"input": t_acc, "output": out, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": 2 + j, "path": "rotation"}})
    tr = b.add(root_positions.astype(np.float32), _FLOAT, "VEC3")
    samplers.append({"input": t_acc, "output": tr, "interpolation": "LINEAR"})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": 2, "path": "translation"}})
    gltf = {
        "asset": {"version": "2.0", "generator": "primocap"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "meshes": [{"primitives": [{"attributes": attrs, "indices": idx, "mode": 4}]}],
        "skins": [{"joints": list(range(2, 2 + J)), "inverseBindMatrices": ibm_acc, "skeleton": 2}],
        "animations": [{"name": "capture", "samplers": samplers, "channels": channels}],
        "buffers": [{"byteLength": len(b.bin)}],
        "bufferViews": b.views,
        "accessors": b.accessors,
    }
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    binb = bytes(b.bin) + b"\x00" * ((-len(b.bin)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binb)
    blob = (
        struct.pack("<III", 0x46546C67, 2, total)
        + struct.pack("<II", len(js), 0x4E4F534A)
        + js
        + struct.pack("<II", len(binb), 0x004E4942)
        + binb
    )
    with atomic_path(path, force=force) as tmp:
        tmp.write_bytes(blob)
    return Path(path)


def write_bvh(
    path: str | Path,
    joint_names: list[str],
    parents: list[int],
    rest_joints: np.ndarray,
    timestamps: np.ndarray,
    rotations: np.ndarray,
    root_positions: np.ndarray,
    force: bool = True,
) -> Path:
    """BVH on the body rig, Y up, centimetres, ZXY Euler channels (opens in Blender; re-imports into primocap).

    primocap's local rotations (world-aligned rest axes) are BVH's rotations with an identity
    rest pose, after turning Z-up into Y-up: R' = C R C^T.
    """
    from scipy.spatial.transform import Rotation

    C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # Z-up -> Y-up
    rj = rest_joints @ C.T * 100.0
    Rl = C @ rotations @ C.T
    children = [[] for _ in joint_names]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    lines = ["HIERARCHY"]
    order = []

    def emit(j, depth):
        ind = "  " * depth
        off = rj[j] - (rj[parents[j]] if parents[j] >= 0 else 0.0)
        lines.append(f"{ind}{'ROOT' if parents[j] < 0 else 'JOINT'} {joint_names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        if parents[j] < 0:
            lines.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        order.append(j)
        if children[j]:
            for c in children[j]:
                emit(c, depth + 1)
        else:
            lines.extend(
                [f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET 0.000000 5.000000 0.000000", f"{ind}  }}"]
            )
        lines.append(f"{ind}}}")

    emit(0, 0)
    T = len(timestamps)
    dt = float(np.median(np.diff(timestamps))) if T > 1 else 1 / 30
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {dt:.8f}"]
    eul = Rotation.from_matrix(Rl.reshape(-1, 3, 3)).as_euler("ZXY", degrees=True).reshape(T, len(joint_names), 3)
    pos = root_positions @ C.T * 100.0
    for t in range(T):
        vals = [f"{x:.5f}" for x in pos[t]]
        for j in order:
            vals += [f"{x:.5f}" for x in eul[t, j]]
        lines.append(" ".join(vals))
    with atomic_path(path, force=force) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return Path(path)

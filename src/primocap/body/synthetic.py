"""A body model built from plain arrays, and a tiny procedural humanoid for tests.

:class:`SyntheticBody` is the smallest complete :class:`~primocap.body.base.BodyModel`: a
template mesh, linear shape directions, a joint regressor (or fixed rest joints), skinning
weights and a kinematic tree, posed with :func:`~primocap.body.base.forward_kinematics` and
:func:`~primocap.body.base.lbs`. There are no pose-corrective blendshapes.

:func:`make_tiny_body` builds a 17-joint, 408-vertex humanoid out of octagonal tubes, one per
bone, in primocap's world frame (Z up, metres, facing -Y, its left side at +X). Its joint names
are the semantic labels themselves, so ``semantic`` is the identity mapping. It has three shape
dimensions: overall height, limb girth and body breadth.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from primocap.body.base import BodyModel, BodyOutput, forward_kinematics, lbs, linear_blend
from primocap.errors import PrimocapError


def _as_tensor(x, dtype=torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype).clone()
    return torch.as_tensor(np.asarray(x), dtype=dtype).clone()


class SyntheticBody(BodyModel):
    """Linear-blend-skinned body from arrays.

    ``rest_vertices(beta) = template + shapedirs @ beta`` and, with a regressor,
    ``rest_joints(beta) = J_regressor @ rest_vertices(beta)``; without one,
    ``rest_joints(beta) = rest_joints + joint_shapedirs @ beta``.

    Args:
        template: (V, 3) mean-shape rest vertices, metres.
        faces: (F, 3) triangle indices.
        weights: (V, J) skinning weights; rows must sum to 1.
        parents: J parent indices, ``-1`` for the root, parents before children.
        joint_names: J names.
        J_regressor: (J, V) joint regressor. Exactly one of ``J_regressor`` / ``rest_joints``.
        rest_joints: (J, 3) mean-shape rest joints (used when there is no regressor).
        joint_shapedirs: (J, 3, S) joint shape directions, only with ``rest_joints``
            (default: joints do not move with shape).
        shapedirs: (V, 3, S) shape directions (default: S = 0, no shape).
        modelled_joints: names driven by the motion prior (default: all).
        semantic: joint name -> semantic label (default: empty).
        body_id: identifier.
    """

    def __init__(
        self,
        template,
        faces,
        weights,
        parents: Sequence[int],
        joint_names: Sequence[str],
        *,
        J_regressor=None,
        rest_joints=None,
        joint_shapedirs=None,
        shapedirs=None,
        modelled_joints: Sequence[str] | None = None,
        semantic: dict[str, str] | None = None,
        body_id: str = "synthetic",
    ):
        super().__init__()
        self.body_id = body_id
        template = _as_tensor(template)
        if template.ndim != 2 or template.shape[1] != 3 or template.shape[0] == 0:
            raise PrimocapError(f"{body_id}: template must be (V, 3), got {tuple(template.shape)}")
        V = template.shape[0]
        parents = [int(p) for p in parents]
        J = len(parents)
        if J == 0 or parents[0] != -1 or any(not (0 <= parents[j] < j) for j in range(1, J)):
            raise PrimocapError(
                f"{body_id}: parents must start with -1 and list parents before children, got {parents}"
            )
        joint_names = [str(n) for n in joint_names]
        if len(joint_names) != J or len(set(joint_names)) != J:
            raise PrimocapError(f"{body_id}: need {J} distinct joint names, got {len(joint_names)}")

        faces_t = torch.as_tensor(np.asarray(faces), dtype=torch.long)
        if faces_t.ndim != 2 or faces_t.shape[1] != 3:
            raise PrimocapError(f"{body_id}: faces must be (F, 3), got {tuple(faces_t.shape)}")
        if faces_t.numel() and (faces_t.min() < 0 or faces_t.max() >= V):
            raise PrimocapError(f"{body_id}: face indices out of range [0, {V})")

        weights = _as_tensor(weights)
        if weights.shape != (V, J):
            raise PrimocapError(f"{body_id}: weights must be ({V}, {J}), got {tuple(weights.shape)}")
        if not torch.allclose(weights.sum(1), torch.ones(V), atol=1e-4):
            raise PrimocapError(f"{body_id}: skinning weight rows must sum to 1")

        if shapedirs is None:
            shapedirs = torch.zeros(V, 3, 0)
        shapedirs = _as_tensor(shapedirs)
        if shapedirs.ndim != 3 or shapedirs.shape[:2] != (V, 3):
            raise PrimocapError(f"{body_id}: shapedirs must be ({V}, 3, S), got {tuple(shapedirs.shape)}")
        S = shapedirs.shape[2]

        if (J_regressor is None) == (rest_joints is None):
            raise PrimocapError(f"{body_id}: give exactly one of J_regressor and rest_joints")
        if J_regressor is not None:
            if joint_shapedirs is not None:
                raise PrimocapError(f"{body_id}: joint_shapedirs only goes with rest_joints")
            reg = _as_tensor(np.asarray(J_regressor.todense()) if hasattr(J_regressor, "todense") else J_regressor)
            if reg.shape != (J, V):
                raise PrimocapError(f"{body_id}: J_regressor must be ({J}, {V}), got {tuple(reg.shape)}")
            # Joints are linear in the shape too: precompute their own template and directions.
            joints0 = reg @ template
            jdirs = torch.einsum("jv,vcs->jcs", reg, shapedirs)
        else:
            joints0 = _as_tensor(rest_joints)
            if joints0.shape != (J, 3):
                raise PrimocapError(f"{body_id}: rest_joints must be ({J}, 3), got {tuple(joints0.shape)}")
            jdirs = torch.zeros(J, 3, S) if joint_shapedirs is None else _as_tensor(joint_shapedirs)
            if jdirs.shape != (J, 3, S):
                raise PrimocapError(f"{body_id}: joint_shapedirs must be ({J}, 3, {S}), got {tuple(jdirs.shape)}")

        self.joint_names = joint_names
        self.parents = parents
        self.shape_dim = S
        self.modelled_joints = list(joint_names if modelled_joints is None else modelled_joints)
        unknown = [n for n in self.modelled_joints if n not in joint_names]
        if unknown:
            raise PrimocapError(f"{body_id}: modelled joints not in the skeleton: {unknown}")
        self.semantic = dict(semantic or {})

        self.register_buffer("template", template, persistent=False)
        self.register_buffer("shapedirs_flat", shapedirs.reshape(V * 3, S).T.contiguous(), persistent=False)
        self.register_buffer("joint_template", joints0, persistent=False)
        self.register_buffer("joint_shapedirs_flat", jdirs.reshape(J * 3, S).T.contiguous(), persistent=False)
        self.register_buffer("weights", weights, persistent=False)
        self.register_buffer("_faces", faces_t, persistent=False)

    @property
    def num_vertices(self) -> int:
        return self.template.shape[0]

    def faces(self) -> torch.Tensor:
        return self._faces

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) or (S,) shape -> (B, V, 3) shaped rest vertices."""
        return linear_blend(self.template, self.shapedirs_flat, self._shape_batch(shape))

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) or (S,) shape -> (B, J, 3) rest joints."""
        return linear_blend(self.joint_template, self.joint_shapedirs_flat, self._shape_batch(shape))

    def forward(self, shape: torch.Tensor, rotations: torch.Tensor, trans: torch.Tensor) -> BodyOutput:
        shape, rotations, trans = self.check_inputs(shape, rotations, trans)
        d = rotations.dtype
        shape = shape.to(d)
        rest_v = self.rest_vertices(shape)
        rest_j = self.rest_joints(shape)
        joints, G = forward_kinematics(self.parents, rotations, rest_j, trans.to(d))
        verts = lbs(rest_v, self.weights.to(d), rest_j, joints, G)
        return BodyOutput(vertices=verts, joints=joints, world_rotations=G)


# -- the tiny humanoid -------------------------------------------------------------------

# name, parent, head (x, y, z), tail, radius. Faces -Y, left at +X, Z up, metres.
_TINY_BONES = [
    ("pelvis", None, (0.0, 0.0, 0.95), (0.0, 0.0, 1.05), 0.12),
    ("spine_low", "pelvis", (0.0, 0.0, 1.05), (0.0, 0.0, 1.22), 0.12),
    ("chest", "spine_low", (0.0, 0.0, 1.22), (0.0, 0.0, 1.45), 0.14),
    ("neck", "chest", (0.0, 0.0, 1.45), (0.0, 0.0, 1.55), 0.05),
    ("head", "neck", (0.0, 0.0, 1.55), (0.0, 0.0, 1.75), 0.09),
    ("l_thigh", "pelvis", (0.1, 0.0, 0.92), (0.1, 0.0, 0.5), 0.07),
    ("l_shin", "l_thigh", (0.1, 0.0, 0.5), (0.1, 0.0, 0.08), 0.05),
    ("l_foot", "l_shin", (0.1, 0.0, 0.08), (0.1, -0.16, 0.03), 0.04),
    ("r_thigh", "pelvis", (-0.1, 0.0, 0.92), (-0.1, 0.0, 0.5), 0.07),
    ("r_shin", "r_thigh", (-0.1, 0.0, 0.5), (-0.1, 0.0, 0.08), 0.05),
    ("r_foot", "r_shin", (-0.1, 0.0, 0.08), (-0.1, -0.16, 0.03), 0.04),
    ("l_upperarm", "chest", (0.19, 0.0, 1.4), (0.45, 0.0, 1.4), 0.045),
    ("l_forearm", "l_upperarm", (0.45, 0.0, 1.4), (0.7, 0.0, 1.4), 0.04),
    ("l_hand", "l_forearm", (0.7, 0.0, 1.4), (0.8, 0.0, 1.4), 0.035),
    ("r_upperarm", "chest", (-0.19, 0.0, 1.4), (-0.45, 0.0, 1.4), 0.045),
    ("r_forearm", "r_upperarm", (-0.45, 0.0, 1.4), (-0.7, 0.0, 1.4), 0.04),
    ("r_hand", "r_forearm", (-0.7, 0.0, 1.4), (-0.8, 0.0, 1.4), 0.035),
]

_SIDES = 8
_RINGS = 3  # head ring, middle ring, tail ring


def make_tiny_body(seed: int = 0) -> SyntheticBody:
    """A 17-joint, 408-vertex, 3-shape-dimension humanoid (see the module doc).

    Each bone is an octagonal tube of 3 rings from its head (the joint) to its tail, capped at
    both ends. The joint regressor averages the head ring, so rest joints follow the shape
    exactly. Vertices are skinned rigidly to their bone, except the head ring, which is shared
    half and half with the parent bone. ``seed`` adds a tiny (< 2 mm), reproducible jitter to the
    radii so that different seeds give slightly different (but valid) bodies.

    Shape dimensions (per unit): 0 stretches Z about the floor by 10% (height),
    1 moves every vertex 20% further from its bone axis (girth; joints unchanged),
    2 scales X by 10% about the mid-plane (breadth).
    """
    rng = np.random.default_rng(seed)
    names = [b[0] for b in _TINY_BONES]
    parents = [-1 if b[1] is None else names.index(b[1]) for b in _TINY_BONES]
    J = len(names)
    verts, axis_pts, faces, weights = [], [], [], []
    reg = np.zeros((J, J * _RINGS * _SIDES))
    ang = 2 * np.pi * np.arange(_SIDES) / _SIDES
    for j, (_, _, head, tail, radius) in enumerate(_TINY_BONES):
        head, tail = np.array(head), np.array(tail)
        d = tail - head
        d /= np.linalg.norm(d)
        helper = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 0, 1.0])
        u = np.cross(d, helper)
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        r = radius + rng.uniform(-0.002, 0.002)
        base = len(verts)
        for k in range(_RINGS):
            c = head + (tail - head) * k / (_RINGS - 1)
            for a in ang:
                verts.append(c + r * (np.cos(a) * u + np.sin(a) * v))
                axis_pts.append(c)
                w = np.zeros(J)
                if k == 0 and parents[j] >= 0:
                    w[j] = w[parents[j]] = 0.5
                else:
                    w[j] = 1.0
                weights.append(w)
        reg[j, base : base + _SIDES] = 1.0 / _SIDES
        for k in range(_RINGS - 1):
            for s in range(_SIDES):
                a0 = base + k * _SIDES + s
                a1 = base + k * _SIDES + (s + 1) % _SIDES
                b0, b1 = a0 + _SIDES, a1 + _SIDES
                faces += [(a0, a1, b1), (a0, b1, b0)]
        last = base + (_RINGS - 1) * _SIDES
        for s in range(1, _SIDES - 1):  # fan caps, oriented outwards
            faces.append((base, base + s + 1, base + s))
            faces.append((last, last + s, last + s + 1))
    verts = np.array(verts)
    axis_pts = np.array(axis_pts)
    shapedirs = np.zeros((len(verts), 3, 3))
    shapedirs[:, :, 0] = 0.1 * verts * np.array([0.0, 0.0, 1.0])  # height about z = 0
    shapedirs[:, :, 1] = 0.2 * (verts - axis_pts)  # girth
    shapedirs[:, 0, 2] = 0.1 * verts[:, 0]  # breadth
    return SyntheticBody(
        template=verts,
        faces=np.array(faces),
        weights=np.array(weights),
        parents=parents,
        joint_names=names,
        J_regressor=reg,
        shapedirs=shapedirs,
        modelled_joints=names,
        semantic={n: n for n in names},
        body_id="synthetic-tiny",
    )

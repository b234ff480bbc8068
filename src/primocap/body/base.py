"""The body-model interface and the functional core shared by the linear-blend-skinning backends.

Every backend maps ``(shape (B, S), local rotations (B, J, 3, 3), root translation (B, 3))``
to ``vertices (B, V, 3)`` and ``joints (B, J, 3)`` in metres, Z up.

Local rotations follow SMPL's convention: joint ``j`` rotates about its own rest head, in axes
aligned with the world at rest, so that its world rotation is ``G_j = G_parent(j) @ R_j`` and
the rest pose is all identities. ``R_0`` is the global orientation. The root translation moves
the root joint away from its rest position: ``joints[:, 0] = rest_joints(shape)[:, 0] + trans``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from primocap.errors import PrimocapError
from primocap.geometry.rotations import rotation_between


@dataclass
class BodyOutput:
    """Output of :meth:`BodyModel.forward`.

    Attributes:
        vertices: (B, V, 3) posed mesh vertices, metres.
        joints: (B, J, 3) posed joint positions (bone heads), metres.
        world_rotations: (B, J, 3, 3) world rotation of each joint relative to its rest frame.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    world_rotations: torch.Tensor


class BodyModel(nn.Module):
    """Abstract body model. Subclasses hold buffers only; no optimisable state.

    Attributes (set by subclasses):
        body_id: identifier stored in checkpoints and results, e.g. ``"anny-cmu_mb"``.
        joint_names: list of J names, parents before children, root first.
        parents: list of J parent indices (``-1`` for the root).
        modelled_joints: names of the joints driven by the motion prior (the others stay at rest).
        shape_dim: S, the length of the shape vector; ``zeros(S)`` is the mean body.
        semantic: mapping from joint name to the semantic label used by retargeting
            (``pelvis``, ``spine_low``, ``spine_mid``, ``chest``, ``neck``, ``head``,
            ``l_collar``, ``l_upperarm``, ``l_forearm``, ``l_hand``, ``l_thigh``, ``l_shin``,
            ``l_foot``, ``l_toe`` and the ``r_`` twins).
        passive_labels: semantic labels of joints that retargeting never drives: they keep their
            rest pose relative to their parent, and the joints below keep their world rotations.
            Every source skeleton then gives the same representation (Anny: the hip joints, the
            mid spine and the upper neck, which only some skeletons have).
    """

    body_id: str
    joint_names: list[str]
    parents: list[int]
    modelled_joints: list[str]
    shape_dim: int
    semantic: dict[str, str]
    passive_labels: frozenset[str] = frozenset()

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def modelled_indices(self) -> list[int]:
        """Indices (into ``joint_names``) of the modelled joints, in joint order."""
        return [i for i, n in enumerate(self.joint_names) if n in set(self.modelled_joints)]

    def faces(self) -> torch.Tensor:
        """(F, 3) long triangle indices into the vertices."""
        raise NotImplementedError

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) shape -> (B, J, 3) rest joint positions, metres."""
        raise NotImplementedError

    def forward(self, shape: torch.Tensor, rotations: torch.Tensor, trans: torch.Tensor) -> BodyOutput:
        """Pose the body.

        Args:
            shape: (B, S) shape parameters, or (1, S) / (S,) broadcast over the batch.
            rotations: (B, J, 3, 3) local joint rotations (see module doc).
            trans: (B, 3) root translation, metres.
        """
        raise NotImplementedError

    # -- helpers shared by backends -------------------------------------------------------
    def check_inputs(self, shape: torch.Tensor, rotations: torch.Tensor, trans: torch.Tensor):
        """Validate shapes and broadcast ``shape`` to the batch. Returns (shape, rotations, trans)."""
        if rotations.ndim != 4 or rotations.shape[-2:] != (3, 3) or rotations.shape[1] != self.num_joints:
            raise PrimocapError(
                f"{self.body_id}: rotations must be (B, {self.num_joints}, 3, 3), got {tuple(rotations.shape)}"
            )
        B = rotations.shape[0]
        if trans.shape != (B, 3):
            raise PrimocapError(f"{self.body_id}: trans must be ({B}, 3), got {tuple(trans.shape)}")
        if shape.ndim == 1:
            shape = shape[None]
        if shape.shape[-1] != self.shape_dim or shape.shape[0] not in (1, B):
            raise PrimocapError(f"{self.body_id}: shape must be ({B} or 1, {self.shape_dim}), got {tuple(shape.shape)}")
        return shape.expand(B, -1), rotations, trans

    def label_indices(self) -> dict[str, int]:
        """Semantic label -> index of the joint that carries it."""
        return {lab: self.joint_names.index(n) for n, lab in self.semantic.items()}

    def leg_length(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B,) rest length hip->knee->ankle (metres), averaged over both legs."""
        J = self.rest_joints(shape)
        inv = self.label_indices()
        total = 0.0
        for s in ("l", "r"):
            a, b, c = (J[:, inv[f"{s}_{p}"]] for p in ("thigh", "shin", "foot"))
            total = total + (b - a).norm(dim=-1) + (c - b).norm(dim=-1)
        return total / 2

    def height(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B,) standing height (metres): vertical extent of the rest-pose mesh."""
        shape = self._shape_batch(shape)
        B = shape.shape[0]
        v = self(shape, self.identity_pose(B, dtype=shape.dtype, device=shape.device), shape.new_zeros(B, 3)).vertices
        return v[..., 2].amax(-1) - v[..., 2].amin(-1)

    def shape_from_leg_length(self, leg_m: float) -> torch.Tensor:
        """A shape vector (S,) whose leg length is close to ``leg_m`` metres.

        The base implementation returns the mean shape; backends with a height control
        (Anny) override it.
        """
        return torch.zeros(self.shape_dim)

    def height_shape(self, u: float) -> torch.Tensor | None:
        """A shape vector (S,) of the mean body at height ``u`` in [0, 1] of the model's range
        (0: its shortest, 1: its tallest), or None where the model has no height control (the
        base implementation; Anny overrides it)."""
        return None

    def _shape_batch(self, shape: torch.Tensor) -> torch.Tensor:
        """(S,) or (B, S) -> (B, S), validated."""
        if shape.ndim == 1:
            shape = shape[None]
        if shape.ndim != 2 or shape.shape[1] != self.shape_dim:
            raise PrimocapError(f"{self.body_id}: shape must be (B, {self.shape_dim}), got {tuple(shape.shape)}")
        return shape

    def t_pose(self, shape: torch.Tensor | None = None) -> torch.Tensor:
        """(J, 3, 3) local rotations of the T-pose of ``shape`` (S,) (default: the mean body):
        each arm straight out sideways and level (upper arm, forearm and hand along the lateral
        axis, x), every other joint at rest; the pose mocap sessions start and end in."""
        shape = torch.zeros(self.shape_dim) if shape is None else shape
        J = self.rest_joints(self._shape_batch(shape))[0]
        inv = self.label_indices()
        R = self.identity_pose(1, dtype=J.dtype)[0]
        size = [1] * self.num_joints  # subtree sizes: the hand points to its largest child
        for c in range(self.num_joints - 1, 0, -1):
            size[self.parents[c]] += size[c]
        for side in ("l", "r"):
            chain = [inv.get(f"{side}_{part}") for part in ("upperarm", "forearm", "hand")]
            if None in chain:
                continue
            kids = [c for c, p in enumerate(self.parents) if p == chain[-1] and c != chain[-1]]
            ends = chain[1:] + [max(kids, key=lambda c: size[c]) if kids else None]
            parent_world = torch.eye(3, dtype=J.dtype)  # the collar and the spine stay at rest
            for j, end in zip(chain, ends):
                if end is None:
                    break
                d = J[end] - J[j]
                world = rotation_between(d, torch.sign(d[0]) * torch.tensor([1.0, 0.0, 0.0], dtype=J.dtype))
                R[j] = parent_world.T @ world
                parent_world = world
        return R

    def identity_pose(self, batch: int = 1, dtype=torch.float32, device=None) -> torch.Tensor:
        """(batch, J, 3, 3) identity rotations (the rest pose)."""
        return torch.eye(3, dtype=dtype, device=device).expand(batch, self.num_joints, 3, 3).clone()


def linear_blend(template: torch.Tensor, dirs_flat: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
    """Linear shape space: (N, 3) template + (B, S) @ (S, 3N) directions -> (B, N, 3), in ``shape``'s dtype."""
    d = shape.dtype
    return template.to(d) + (shape @ dirs_flat.to(d)).view(shape.shape[0], -1, 3)


def world_rotations(parents: list[int], rotations: torch.Tensor) -> torch.Tensor:
    """Chain local rotations to world rotations: (..., J, 3, 3) -> (..., J, 3, 3), G_j = G_p R_j.

    ``parents`` must list parents before children (``parents[j] < j``).
    """
    G = [rotations[..., 0, :, :]]
    for j in range(1, len(parents)):
        G.append(G[parents[j]] @ rotations[..., j, :, :])
    return torch.stack(G, dim=-3)


def forward_kinematics(
    parents: list[int], rotations: torch.Tensor, rest_joints: torch.Tensor, trans: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed joints from local rotations about rest heads.

    Args:
        parents: J parent indices, parents before children.
        rotations: (B, J, 3, 3) local rotations in world-aligned rest axes.
        rest_joints: (B, J, 3) rest joint positions, metres.
        trans: (B, 3) root translation, metres.
    Returns:
        joints (B, J, 3) and world rotations G (B, J, 3, 3).
    """
    G = world_rotations(parents, rotations)
    pos = [rest_joints[:, 0] + trans]
    for j in range(1, len(parents)):
        p = parents[j]
        pos.append(pos[p] + (G[:, p] @ (rest_joints[:, j] - rest_joints[:, p])[..., None])[..., 0])
    return torch.stack(pos, dim=1), G


def lbs(
    rest_vertices: torch.Tensor,
    weights: torch.Tensor,
    rest_joints: torch.Tensor,
    joints: torch.Tensor,
    G: torch.Tensor,
) -> torch.Tensor:
    """Dense linear blend skinning.

    Args:
        rest_vertices: (B, V, 3) shaped rest vertices.
        weights: (V, J) skinning weights (rows sum to 1).
        rest_joints: (B, J, 3), joints: (B, J, 3) posed, G: (B, J, 3, 3) world rotations.
    Returns:
        (B, V, 3) posed vertices: sum_j w_vj (G_j (v - rest_j) + joint_j).
    """
    t = joints - (G @ rest_joints[..., None])[..., 0]  # (B, J, 3)
    A = torch.einsum("vj,bjkl->bvkl", weights, G)  # (B, V, 3, 3)
    b = torch.einsum("vj,bjk->bvk", weights, t)
    return (A @ rest_vertices[..., None])[..., 0] + b

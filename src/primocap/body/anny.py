"""Anny (NAVER LABS, Apache-2.0) behind primocap's body interface: the embedded default body.

We use Anny's CMU MotionBuilder rig (``cmu_mb``: 31 joints named as in the CMU BVH
conversions) so that CMU BVH maps one to one, at two resolutions of the same body:

- ``"full"``: Anny's default topology (13,718 vertices), for outputs and metrics;
- ``"decimated"``: the ``notoes_collapse10pc`` topology Anny ships (1,229 vertices), for
  losses and fitting.

Pose convention (read from ``anny.utils.kinematics.forward_kinematic``): with Anny's
``local-ref`` parameterisation and ``root_identity_orientation``, the per-bone delta rotation
``D_c`` is expressed in world-aligned rest axes and composes as ``G_c = G_parent @ D_c`` —
exactly primocap's (SMPL's) convention — and the root delta ``[D_0 | d_0]`` is the world pose
of the root bone (its head lands on ``d_0``). We pass ``d_0 = trans`` and add the shaped rest
root head afterwards, so ``trans = 0`` with identity rotations reproduces the rest mesh.

Frame: Z up, metres, facing -Y, the body's left at +X; the rest pose is an A-pose.

Shape: Anny's six phenotype parameters (gender, age, muscle, weight, height, proportions) in
[0, 1]. primocap's shape vector ``beta`` (B, 6) is unconstrained and maps to phenotypes by
``phenotype = sigmoid(4 * (beta + 0.01))``: ``beta = 0`` is (nearly) the mean body, slightly
off the piecewise-linear kink at 0.5 so that optimisation from ``beta = 0`` has a gradient
from both sides, and the slope at 0 is 1.

The first construction of a rig builds Anny's model data (1-2 minutes, ~0.8 GB) into a cache:
``$ANNY_CACHE_DIR`` if set, else ``~/.cache/primocap/anny``. Later constructions load it in
seconds.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
from pathlib import Path

import torch


@contextlib.contextmanager
def _silenced_fds(*fds: int):
    """Point the OS-level file descriptors ``fds`` at /dev/null for the block (C code printing too)."""
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        for fd, s in zip(fds, saved):
            os.dup2(s, fd)
            os.close(s)
        os.close(devnull)


# Anny skins with NVIDIA warp, whose start-up banner (stdout) would pollute our --json output and
# whose native "no CUDA driver" warning (stderr) would precede every command on a CPU machine.
with contextlib.redirect_stdout(io.StringIO()):
    import sys as _sys

    _sys.stdout.flush()
    _sys.stderr.flush()
    with _silenced_fds(1, 2):
        import anny.skinning.warp_skinning  # noqa: F401
        import anny.utils.warp_mesh_utils  # noqa: F401
        import warp

        warp.config.log_level = getattr(warp, "LOG_WARNING", 30)
        warp.init()
from anny.models.rigged_model import RiggedModelWithLinearBlendShapes  # noqa: E402

# Anny's warp skinning builds its kernel anew at every call (warp walks and hashes the kernel's
# source each time: a third of a 40-frame skinning's forward and backward on CPU), though the
# kernel depends on its arguments only (bone count, dtypes): built once per arguments instead
_skin = anny.skinning.warp_skinning
if not hasattr(_skin.get_kernel, "cache_info"):
    _skin.get_kernel = functools.cache(_skin.get_kernel)

from primocap.body.base import BodyModel, BodyOutput
from primocap.errors import PrimocapError

RIG = "cmu_mb"
TOPOLOGIES = {"full": "anny", "decimated": "notoes_collapse10pc"}
PHENOTYPE_LABELS = ["gender", "age", "muscle", "weight", "height", "proportions"]
SHAPE_OFFSET = 0.01
SHAPE_SLOPE = 4.0

#: joints driven by the motion prior: everything but the zero-length hip joints, toes, thumbs
#: and fingers (the paper drops SMPL's feet and keeps 20 joints; we keep the feet as ankles).
MODELLED_JOINTS = [
    "Hips",
    "LeftUpLeg",
    "LeftLeg",
    "LeftFoot",
    "LowerBack",
    "Spine",
    "Spine1",
    "LeftShoulder",
    "LeftArm",
    "LeftForeArm",
    "LeftHand",
    "Neck",
    "Neck1",
    "Head",
    "RightShoulder",
    "RightArm",
    "RightForeArm",
    "RightHand",
    "RightUpLeg",
    "RightLeg",
    "RightFoot",
]

#: joints only some source skeletons have (CMU's ASF: yes; Bandai Namco: no): never driven
PASSIVE_LABELS = frozenset({"l_hipjoint", "r_hipjoint", "spine_mid", "neck_upper"})

SEMANTIC = {
    "Hips": "pelvis",
    "LowerBack": "spine_low",
    "Spine": "spine_mid",
    "Spine1": "chest",
    "Neck": "neck",
    "Neck1": "neck_upper",
    "Head": "head",
    "LHipJoint": "l_hipjoint",
    "LeftUpLeg": "l_thigh",
    "LeftLeg": "l_shin",
    "LeftFoot": "l_foot",
    "LeftToeBase": "l_toe",
    "LeftShoulder": "l_collar",
    "LeftArm": "l_upperarm",
    "LeftForeArm": "l_forearm",
    "LeftHand": "l_hand",
    "LThumb": "l_thumb",
    "LeftFingerBase": "l_fingerbase",
    "LeftHandFinger1": "l_finger",
    "RHipJoint": "r_hipjoint",
    "RightUpLeg": "r_thigh",
    "RightLeg": "r_shin",
    "RightFoot": "r_foot",
    "RightToeBase": "r_toe",
    "RightShoulder": "r_collar",
    "RightArm": "r_upperarm",
    "RightForeArm": "r_forearm",
    "RightHand": "r_hand",
    "RThumb": "r_thumb",
    "RightFingerBase": "r_fingerbase",
    "RightHandFinger1": "r_finger",
}


def anny_cache_dir() -> Path:
    """Where Anny's built model data is cached (``$ANNY_CACHE_DIR`` or ``~/.cache/primocap/anny``)."""
    env = os.environ.get("ANNY_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "primocap" / "anny"


def beta_to_phenotype(beta: torch.Tensor) -> torch.Tensor:
    """(..., 6) unconstrained shape -> (..., 6) Anny phenotypes in (0, 1)."""
    return torch.sigmoid(SHAPE_SLOPE * (beta + SHAPE_OFFSET))


def phenotype_to_beta(phenotype: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`beta_to_phenotype`; phenotypes are clamped to [1e-4, 1 - 1e-4]."""
    p = phenotype.clamp(1e-4, 1 - 1e-4)
    return torch.logit(p) / SHAPE_SLOPE - SHAPE_OFFSET


def _build_anny(topology: str, skinning: str):
    try:
        import anny
        import anny.paths
    except ImportError as e:  # pragma: no cover - anny is a core dependency
        raise PrimocapError("the Anny body model is not installed", hint="pip install anny") from e
    if "ANNY_CACHE_DIR" not in os.environ:
        anny.paths.set_anny_cache_path(anny_cache_dir())
    return anny.Anny(rig=RIG, topology=topology, skinning_method=skinning)


class AnnyBody(BodyModel):
    """Anny with the ``cmu_mb`` rig, float32 by default.

    Args:
        resolution: ``"full"`` (13,718 vertices) or ``"decimated"`` (1,229 vertices).
        skinning: Anny's skinning method (``"warp_lbs"`` is fast on CPU and differentiable).
        dtype: floating dtype of the buffers.
    """

    def __init__(self, resolution: str = "decimated", skinning: str = "warp_lbs", dtype=torch.float32):
        super().__init__()
        if resolution not in TOPOLOGIES:
            raise PrimocapError(f"unknown Anny resolution {resolution!r}; choose from {sorted(TOPOLOGIES)}")
        self.resolution = resolution
        self.body_id = f"anny-{RIG}"
        model = _build_anny(TOPOLOGIES[resolution], skinning)
        model = model.to(dtype)
        self.model = model
        self.joint_names = list(model.bone_labels)
        self.parents = [int(p) for p in model.bone_parents]
        if list(model.phenotype_labels) != PHENOTYPE_LABELS:
            raise PrimocapError(f"unexpected Anny phenotype labels {model.phenotype_labels}")
        self.shape_dim = len(PHENOTYPE_LABELS)
        self.modelled_joints = list(MODELLED_JOINTS)
        self.semantic = {n: SEMANTIC[n] for n in self.joint_names if n in SEMANTIC}
        self.passive_labels = PASSIVE_LABELS
        self.register_buffer("_faces", model.get_triangular_faces().long(), persistent=False)

    @property
    def num_vertices(self) -> int:
        return int(self.model.template_vertices.shape[0])

    def faces(self) -> torch.Tensor:
        return self._faces

    def skinning(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-vertex joint influences: indices (V, K) long and weights (V, K) summing to 1."""
        return self.model.vertex_bone_indices.long(), self.model.vertex_bone_weights.float()

    def _blendshape_coeffs(self, shape: torch.Tensor) -> torch.Tensor:
        m = self.model
        phen = beta_to_phenotype(shape.to(m.dtype))
        zeros = torch.zeros(phen.shape[0], 0, dtype=m.dtype, device=phen.device)
        return m._get_phenotype_blendshape_coefficients(phen, zeros, zeros)

    def rest_model(self, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Anny's rest model for (B, S) shapes: rest_vertices (B,V,3), rest_bone_heads (B,J,3), ..."""
        if shape.ndim == 1:
            shape = shape[None]
        return self.model.get_rest_model(self._blendshape_coeffs(shape))

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        return self.rest_model(shape)["rest_bone_heads"]

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        return self.rest_model(shape)["rest_vertices"]

    def shape_from_leg_length(self, leg_m: float) -> torch.Tensor:
        """Mean body with Anny's ``height`` phenotype chosen so that the leg is ``leg_m`` long
        (clamped to the phenotype range [0, 1]: about 1.13 m to 2.15 m tall)."""
        grid = torch.linspace(0.02, 0.98, 9)
        betas = torch.zeros(len(grid), self.shape_dim)
        betas[:, PHENOTYPE_LABELS.index("height")] = phenotype_to_beta(grid)
        with torch.no_grad():
            legs = self.leg_length(betas).double().numpy()
        import numpy as np

        return self._with_height_phenotype(float(np.interp(leg_m, legs, grid.double().numpy())))

    def height_shape(self, u: float) -> torch.Tensor:
        """Mean body with Anny's ``height`` phenotype at 0.02 + 0.96 ``u`` (``u`` clamped to
        [0, 1]: about 1.13 m to 2.15 m tall, as :meth:`shape_from_leg_length`'s range)."""
        return self._with_height_phenotype(0.02 + 0.96 * min(max(float(u), 0.0), 1.0))

    def _with_height_phenotype(self, p: float) -> torch.Tensor:
        """(S,) the mean body's shape with its ``height`` phenotype set to ``p`` in (0, 1)."""
        beta = torch.zeros(self.shape_dim)
        beta[PHENOTYPE_LABELS.index("height")] = phenotype_to_beta(torch.tensor(p))
        return beta

    def forward(self, shape: torch.Tensor, rotations: torch.Tensor, trans: torch.Tensor) -> BodyOutput:
        B = rotations.shape[0]
        if shape.ndim == 1:
            shape = shape[None]
        # validate (without expanding: Anny broadcasts a batch-1 shape over the poses itself)
        self.check_inputs(shape, rotations, trans)
        m = self.model
        rotations = rotations.to(m.dtype)
        deltas = torch.zeros(B, self.num_joints, 4, 4, dtype=m.dtype, device=rotations.device)
        deltas[..., :3, :3] = rotations
        deltas[..., 3, 3] = 1.0
        deltas[:, 0, :3, 3] = trans.to(m.dtype)
        coeffs = self._blendshape_coeffs(shape)
        out = RiggedModelWithLinearBlendShapes.forward(m, deltas, coeffs)
        root = out["rest_bone_heads"][:, :1]  # (B or 1, 1, 3)
        vertices = out["vertices"] + root
        joints = out["bone_poses"][..., :3, 3] + root
        G = out["bone_poses"][..., :3, :3] @ out["rest_bone_poses"][..., :3, :3].transpose(-1, -2)
        return BodyOutput(vertices=vertices, joints=joints, world_rotations=G)

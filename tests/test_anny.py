"""AnnyBody: topology, rig, pose convention (G_j = G_parent @ R_j), shape mapping, gradients, input checks."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import roma
import torch

from primocap.body.anny import (
    MODELLED_JOINTS,
    PHENOTYPE_LABELS,
    AnnyBody,
    beta_to_phenotype,
    phenotype_to_beta,
)
from primocap.data.jointmaps import BUILTIN_MAPS
from primocap.errors import PrimocapError

CMU_JOINTS = [
    "Hips",
    "LHipJoint",
    "LeftUpLeg",
    "LeftLeg",
    "LeftFoot",
    "LeftToeBase",
    "LowerBack",
    "Spine",
    "Spine1",
    "LeftShoulder",
    "LeftArm",
    "LeftForeArm",
    "LeftHand",
    "LThumb",
    "LeftFingerBase",
    "LeftHandFinger1",
    "Neck",
    "Neck1",
    "Head",
    "RightShoulder",
    "RightArm",
    "RightForeArm",
    "RightHand",
    "RThumb",
    "RightFingerBase",
    "RightHandFinger1",
    "RHipJoint",
    "RightUpLeg",
    "RightLeg",
    "RightFoot",
    "RightToeBase",
]

GEN = torch.Generator().manual_seed(0)


def rand_rotvec(*shape, scale=0.6):
    return torch.randn(*shape, 3, generator=GEN) * scale


def rest(body, shape=None):
    shape = torch.zeros(1, body.shape_dim) if shape is None else shape.reshape(1, -1)
    with torch.no_grad():
        return body.rest_vertices(shape)[0], body.rest_joints(shape)[0]


def idx(body, *names):
    return [body.joint_names.index(n) for n in names]


# ------------------------------------------------------------------------- topology and rig
@pytest.mark.parametrize("fixture, nv", [("anny_decimated", 1229), ("anny_full", 13718)])
def test_vertex_count_and_faces(request, fixture, nv):
    body = request.getfixturevalue(fixture)
    assert body.num_vertices == nv
    F = body.faces()
    assert F.dtype == torch.long and F.ndim == 2 and F.shape[1] == 3 and len(F) > nv
    assert int(F.min()) == 0 and int(F.max()) == nv - 1
    # no degenerate (repeated-index) triangles, every vertex used
    assert not ((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])).any()
    assert torch.unique(F).numel() == nv
    # no zero-area triangles at rest
    v, _ = rest(body)
    area = torch.linalg.cross(v[F[:, 1]] - v[F[:, 0]], v[F[:, 2]] - v[F[:, 0]]).norm(dim=-1) / 2
    assert float(area.min()) > 0
    out = body(torch.zeros(6), body.identity_pose(2), torch.zeros(2, 3))
    assert out.vertices.shape == (2, nv, 3)


def test_rig_is_cmu(anny_decimated):
    body = anny_decimated
    assert body.body_id == "anny-cmu_mb"
    assert body.num_joints == 31
    assert body.joint_names == CMU_JOINTS
    assert body.parents[0] == -1 and all(0 <= p < j for j, p in enumerate(body.parents) if j > 0)
    P = dict(zip(body.joint_names, body.parents))
    name = body.joint_names
    assert name[P["LeftForeArm"]] == "LeftArm" and name[P["LeftArm"]] == "LeftShoulder"
    assert name[P["LeftUpLeg"]] == "LHipJoint" and name[P["LHipJoint"]] == "Hips"
    assert name[P["Head"]] == "Neck1" and name[P["LeftShoulder"]] == "Spine1"
    # the CMU built-in map covers every rig joint except thumbs and fingers
    cmu = BUILTIN_MAPS["cmu"]
    for n in body.joint_names:
        if n in cmu:
            assert body.semantic[n] == cmu[n]
    assert set(body.modelled_joints) == set(MODELLED_JOINTS) and len(body.modelled_indices) == 21
    assert body.shape_dim == len(PHENOTYPE_LABELS) == 6


def test_rest_frame_z_up_facing_minus_y(anny_decimated):
    v, J = rest(anny_decimated)
    b = anny_decimated
    hips, head, lhand, rhand, lfoot, ltoe = idx(b, "Hips", "Head", "LeftHand", "RightHand", "LeftFoot", "LeftToeBase")
    assert J[head, 2] > J[hips, 2] + 0.4  # Z up
    assert J[lhand, 0] > 0.2 and J[rhand, 0] < -0.2  # the body's left at +X
    assert J[ltoe, 1] < J[lfoot, 1] - 0.05  # toes point to -Y: facing -Y
    assert J[lhand, 2] < J[head, 2] - 0.3  # A-pose: hands well below the head
    height = float(v[:, 2].max() - v[:, 2].min())
    assert 1.5 < height < 1.9


@pytest.mark.parametrize("shape", [None, torch.tensor([0.5, -0.3, 0.2, -0.4, 0.7, 0.1])])
def test_t_pose_puts_the_arms_straight_out_and_level(anny_decimated, shape):
    """Each arm straight out sideways, level (elbow and wrist on the shoulder's horizontal lateral
    line, the rest-pose bone lengths kept), every other joint at rest."""
    b = anny_decimated
    R = b.t_pose(shape)
    s = torch.zeros(6) if shape is None else shape
    J = b(s, R[None], torch.zeros(1, 3)).joints[0]
    J0 = b.rest_joints(s[None])[0]
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        sh, el, wr = idx(b, f"{side}Arm", f"{side}ForeArm", f"{side}Hand")
        for a, c in ((sh, el), (el, wr)):
            d = J[c] - J[a]
            torch.testing.assert_close(d.norm(), (J0[c] - J0[a]).norm(), atol=1e-5, rtol=0)
            assert float(d[0]) * sign > 0.99 * float(d.norm())  # along +X for the left arm, -X for the right
    arms = {i for n in ("Arm", "ForeArm", "Hand") for i in idx(b, f"Left{n}", f"Right{n}")}
    others = [j for j in range(b.num_joints) if j not in arms]
    torch.testing.assert_close(R[others], torch.eye(3).expand(len(others), 3, 3))


def test_unknown_resolution():
    with pytest.raises(PrimocapError, match="resolution"):
        AnnyBody("medium")


# ------------------------------------------------------------------------- pose convention
@pytest.mark.parametrize("fixture", ["anny_decimated", "anny_full"])
def test_identity_pose_is_rest(request, fixture):
    body = request.getfixturevalue(fixture)
    for shape in (torch.zeros(6), torch.tensor([0.5, -0.3, 0.2, -0.4, 0.7, 0.1])):
        v, J = rest(body, shape)
        out = body(shape, body.identity_pose(1), torch.zeros(1, 3))
        torch.testing.assert_close(out.vertices[0], v, atol=1e-5, rtol=0)
        torch.testing.assert_close(out.joints[0], J, atol=1e-5, rtol=0)
        torch.testing.assert_close(out.world_rotations[0], torch.eye(3).expand(31, 3, 3), atol=1e-5, rtol=0)


def test_child_rotation_convention(anny_decimated):
    """Rotating LeftArm by R moves LeftForeArm to arm + R (forearm - arm) and leaves the right side alone."""
    body = anny_decimated
    v0, J0 = rest(body)
    ia, ifa, ih = idx(body, "LeftArm", "LeftForeArm", "LeftHand")
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, -0.5, 0.8]))
    pose = body.identity_pose(1)
    pose[0, ia] = R
    out = body(torch.zeros(6), pose, torch.zeros(1, 3))
    J = out.joints[0]
    torch.testing.assert_close(J[ia], J0[ia], atol=1e-5, rtol=0)
    torch.testing.assert_close(J[ifa], J0[ia] + R @ (J0[ifa] - J0[ia]), atol=1e-5, rtol=0)
    torch.testing.assert_close(J[ih], J0[ia] + R @ (J0[ih] - J0[ia]), atol=1e-5, rtol=0)
    for j in (ia, ifa, ih):
        torch.testing.assert_close(out.world_rotations[0, j], R, atol=1e-5, rtol=0)
    right = v0[:, 0] < -0.05
    torch.testing.assert_close(out.vertices[0, right], v0[right], atol=1e-5, rtol=0)
    # composition: a further rotation of the forearm acts in world-aligned rest axes
    R2 = roma.rotvec_to_rotmat(torch.tensor([-0.7, 0.2, 0.4]))
    pose[0, ifa] = R2
    J = body(torch.zeros(6), pose, torch.zeros(1, 3)).joints[0]
    expected = J0[ia] + R @ (J0[ifa] - J0[ia]) + R @ R2 @ (J0[ih] - J0[ifa])
    torch.testing.assert_close(J[ih], expected, atol=1e-5, rtol=0)


def test_root_rotation_and_translation(anny_decimated):
    body = anny_decimated
    v0, J0 = rest(body)
    R0 = roma.rotvec_to_rotmat(torch.tensor([0.1, 0.2, 1.3]))
    t = torch.tensor([[0.5, -1.0, 0.2]])
    pose = body.identity_pose(1)
    pose[0, 0] = R0
    out = body(torch.zeros(6), pose, t)
    torch.testing.assert_close(out.joints[0, 0], J0[0] + t[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.joints[0], (J0 - J0[0]) @ R0.T + J0[0] + t[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.vertices[0], (v0 - J0[0]) @ R0.T + J0[0] + t[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.world_rotations[0], R0.expand(31, 3, 3), atol=1e-5, rtol=0)


def test_translation_only(anny_decimated):
    body = anny_decimated
    v0, J0 = rest(body)
    t = torch.tensor([[1.0, 2.0, -0.5], [0.0, 0.0, 0.0]])
    out = body(torch.zeros(6), body.identity_pose(2), t)
    torch.testing.assert_close(out.vertices, v0 + t[:, None], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.joints, J0 + t[:, None], atol=1e-5, rtol=0)


def test_decimated_and_full_share_joints(anny_decimated, anny_full):
    shape = torch.tensor([0.3, -0.2, 0.5, 0.1, -0.4, 0.2])
    R = roma.rotvec_to_rotmat(rand_rotvec(3, 31))
    t = torch.randn(3, 3, generator=GEN)
    od = anny_decimated(shape, R, t)
    of = anny_full(shape, R, t)
    torch.testing.assert_close(od.joints, of.joints, atol=1e-5, rtol=0)
    torch.testing.assert_close(od.world_rotations, of.world_rotations, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        anny_decimated.rest_joints(shape[None]), anny_full.rest_joints(shape[None]), atol=1e-5, rtol=0
    )
    # same body: the decimated surface lies on (close to) the full one
    vd, vf = od.vertices[0], of.vertices[0]
    d = torch.cdist(vd, vf).min(dim=1).values
    assert float(d.median()) < 0.01 and float(d.max()) < 0.05


def test_batch_shape_broadcast(anny_decimated):
    body = anny_decimated
    R = roma.rotvec_to_rotmat(rand_rotvec(2, 31))
    t = torch.zeros(2, 3)
    s = torch.tensor([0.2, 0.1, -0.3, 0.0, 0.4, -0.1])
    a = body(s, R, t)
    b = body(s[None], R, t)
    c = body(s[None].expand(2, -1), R, t)
    torch.testing.assert_close(a.vertices, b.vertices)
    torch.testing.assert_close(a.vertices, c.vertices, atol=1e-6, rtol=0)
    # per-item shapes are used per item
    s2 = torch.stack([s, torch.zeros(6)])
    d = body(s2, R, t)
    torch.testing.assert_close(d.vertices[0], a.vertices[0], atol=1e-6, rtol=0)
    assert float((d.vertices[1] - a.vertices[1]).abs().max()) > 1e-3


@pytest.mark.parametrize("in_dtype", [torch.float32, torch.float64])
def test_float32_outputs(anny_decimated, in_dtype):
    body = anny_decimated
    out = body(torch.zeros(6, dtype=in_dtype), body.identity_pose(2, dtype=in_dtype), torch.zeros(2, 3, dtype=in_dtype))
    for x in (out.vertices, out.joints, out.world_rotations):
        assert x.dtype == torch.float32
        assert torch.isfinite(x).all()
    assert body.rest_joints(torch.zeros(1, 6)).dtype == torch.float32


# ------------------------------------------------------------------------- shape
def test_beta_phenotype_round_trip():
    b = torch.linspace(-1.5, 1.5, 301)[:, None].expand(-1, 6).clone()
    torch.testing.assert_close(phenotype_to_beta(beta_to_phenotype(b)), b, atol=1e-4, rtol=0)
    p = torch.linspace(0.01, 0.99, 99, dtype=torch.float64)
    torch.testing.assert_close(beta_to_phenotype(phenotype_to_beta(p)), p, atol=1e-9, rtol=0)
    # phenotypes at the ends are clamped, not infinite
    assert torch.isfinite(phenotype_to_beta(torch.tensor([0.0, 1.0]))).all()
    ph = beta_to_phenotype(torch.randn(1000, 6, generator=GEN) * 5)
    assert float(ph.min()) >= 0 and float(ph.max()) <= 1


def test_beta_zero_is_near_but_not_at_the_kink():
    p0 = beta_to_phenotype(torch.zeros(6))
    assert (p0 != 0.5).all()
    assert torch.allclose(p0, torch.full((6,), 0.5), atol=0.02)
    # slope ~1 at beta = 0
    b = torch.zeros(6, requires_grad=True)
    beta_to_phenotype(b).sum().backward()
    torch.testing.assert_close(b.grad, torch.ones(6), atol=1e-2, rtol=0)


@pytest.mark.parametrize("leg_m", [0.75, 0.8, 0.85, 0.9, 0.95])
def test_shape_from_leg_length(anny_decimated, leg_m):
    beta = anny_decimated.shape_from_leg_length(leg_m)
    assert beta.shape == (6,)
    assert (beta[[i for i, n in enumerate(PHENOTYPE_LABELS) if n != "height"]] == 0).all()
    got = float(anny_decimated.leg_length(beta[None])[0])
    assert abs(got - leg_m) < 0.005, (leg_m, got)


def test_height_phenotype_grows_the_body(anny_decimated):
    lo = anny_decimated.shape_from_leg_length(0.75)
    hi = anny_decimated.shape_from_leg_length(0.95)
    vlo, _ = rest(anny_decimated, lo)
    vhi, _ = rest(anny_decimated, hi)
    h = lambda v: float(v[:, 2].max() - v[:, 2].min())  # noqa: E731
    assert h(vhi) > h(vlo) + 0.3


# ------------------------------------------------------------------------- gradients
def test_gradients_flow(anny_decimated):
    body = anny_decimated
    rv = rand_rotvec(2, 31).requires_grad_(True)
    shape = torch.full((1, 6), 0.3).requires_grad_(True)
    trans = torch.zeros(2, 3, requires_grad=True)
    out = body(shape, roma.rotvec_to_rotmat(rv), trans)
    (out.vertices.square().sum() + out.joints.square().sum()).backward()
    for g in (rv.grad, shape.grad, trans.grad):
        assert g is not None and torch.isfinite(g).all()
    # every modelled joint's rotation moves the surface
    per_joint = rv.grad.abs().sum(dim=(0, 2))
    assert (per_joint[body.modelled_indices] > 0).all()
    assert (shape.grad.abs() > 0).all()
    assert (trans.grad.abs() > 0).all()


def test_shape_gradient_matches_finite_difference(anny_decimated):
    body = anny_decimated
    R = roma.rotvec_to_rotmat(rand_rotvec(1, 31))
    t = torch.zeros(1, 3)
    w = torch.randn(body.num_vertices, 3, generator=GEN)

    def f(s):
        return (body(s, R, t).vertices[0] * w).sum()

    s0 = torch.tensor([[0.3, -0.2, 0.25, 0.4, 0.35, -0.3]], requires_grad=True)
    f(s0).backward()
    eps = 1e-2
    for k in range(6):
        e = torch.zeros(1, 6)
        e[0, k] = eps
        with torch.no_grad():
            fd = (f(s0 + e) - f(s0 - e)) / (2 * eps)
        g = s0.grad[0, k]
        assert abs(float(fd - g)) <= 0.05 * abs(float(fd)) + 0.05, (PHENOTYPE_LABELS[k], float(fd), float(g))


def test_rotation_gradient_matches_finite_difference(anny_decimated):
    body = anny_decimated
    j = body.joint_names.index("LeftForeArm")
    rv = rand_rotvec(1, 31)
    w = torch.randn(body.num_vertices, 3, generator=GEN)

    def f(x):
        return (body(torch.zeros(6), roma.rotvec_to_rotmat(x), torch.zeros(1, 3)).vertices[0] * w).sum()

    x = rv.clone().requires_grad_(True)
    f(x).backward()
    eps = 1e-2
    for k in range(3):
        e = torch.zeros_like(rv)
        e[0, j, k] = eps
        with torch.no_grad():
            fd = (f(rv + e) - f(rv - e)) / (2 * eps)
        g = x.grad[0, j, k]
        assert abs(float(fd - g)) <= 0.05 * abs(float(fd)) + 0.05


# ------------------------------------------------------------------------- input checks
@pytest.mark.parametrize(
    "shape, rot, trans, match",
    [
        ((6,), (2, 31, 3), (2, 3), "rotations"),
        ((6,), (2, 30, 3, 3), (2, 3), "rotations"),
        ((6,), (2, 31, 3, 4), (2, 3), "rotations"),
        ((6,), (31, 3, 3), (1, 3), "rotations"),
        ((6,), (2, 31, 3, 3), (2, 2), "trans"),
        ((6,), (2, 31, 3, 3), (3, 3), "trans"),
        ((6,), (2, 31, 3, 3), (3,), "trans"),
        ((5,), (2, 31, 3, 3), (2, 3), "shape"),
        ((3, 6), (2, 31, 3, 3), (2, 3), "shape"),
        ((1, 10), (2, 31, 3, 3), (2, 3), "shape"),
    ],
)
def test_check_inputs_errors(anny_decimated, shape, rot, trans, match):
    with pytest.raises(PrimocapError, match=match) as e:
        anny_decimated(torch.zeros(shape), torch.zeros(rot), torch.zeros(trans))
    assert "anny-cmu_mb" in str(e.value)


def test_check_inputs_broadcasts_shape(anny_decimated):
    s, R, t = anny_decimated.check_inputs(torch.zeros(6), anny_decimated.identity_pose(4), torch.zeros(4, 3))
    assert s.shape == (4, 6) and R.shape == (4, 31, 3, 3) and t.shape == (4, 3)


def test_identity_pose_helper(anny_decimated):
    P = anny_decimated.identity_pose(3, dtype=torch.float64)
    assert P.shape == (3, 31, 3, 3) and P.dtype == torch.float64
    P[0, 0, 0, 0] = 5.0  # a fresh tensor, not a view of a shared eye
    assert anny_decimated.identity_pose(1)[0, 0, 0, 0] == 1.0
    np.testing.assert_allclose(P[1].numpy(), np.broadcast_to(np.eye(3), (31, 3, 3)))


def test_skinning_kernel_built_once_skins_as_a_fresh_one(anny_decimated):
    """The warp skinning kernel is built once per arguments (cached): a skinning then gives the
    vertices and gradients of one with a freshly built kernel."""
    import anny.skinning.warp_skinning as ws

    body = anny_decimated
    g = torch.Generator().manual_seed(0)
    R = roma.rotvec_to_rotmat(torch.randn(3, body.num_joints, 3, generator=g) * 0.3)
    R.requires_grad_(True)
    tr = torch.zeros(3, 3)
    beta = torch.zeros(1, body.shape_dim)

    def skin():
        R.grad = None
        V = body(beta, R, tr).vertices
        V.pow(2).sum().backward()
        return V.detach(), R.grad.clone()

    V1, G1 = skin()
    hits = ws.get_kernel.cache_info().hits
    V2, G2 = skin()
    assert ws.get_kernel.cache_info().hits > hits  # built once
    fresh = ws.get_kernel.__wrapped__
    try:
        ws.get_kernel = fresh  # a kernel built anew at every call, as Anny does
        V3, G3 = skin()
    finally:
        ws.get_kernel = functools.cache(fresh)
    assert torch.equal(V1, V2) and torch.equal(V1, V3) and torch.equal(G1, G3)

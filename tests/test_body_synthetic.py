import math
import time

import numpy as np
import pytest
import torch

from primocap.body.base import BodyModel
from primocap.body.synthetic import SyntheticBody, make_tiny_body
from primocap.errors import PrimocapError
from primocap.geometry.rotations import axis_angle_to_rotmat

SEMANTIC_LABELS = {
    "pelvis",
    "spine_low",
    "spine_mid",
    "chest",
    "neck",
    "head",
    *(f"{s}_{p}" for s in "lr" for p in ("collar", "upperarm", "forearm", "hand", "thigh", "shin", "foot", "toe")),
}


@pytest.fixture(scope="module")
def body():
    return make_tiny_body()


def _rot(axis, deg, dtype=torch.float32):
    v = torch.tensor(axis, dtype=dtype) * math.radians(deg)
    return axis_angle_to_rotmat(v)


def test_tiny_body_conventions(body):
    assert isinstance(body, BodyModel)
    assert body.body_id == "synthetic-tiny"
    assert 7 <= body.num_joints <= 20 and 200 <= body.num_vertices <= 1000
    assert body.shape_dim == 3
    assert all(body.parents[j] < j for j in range(1, body.num_joints)) and body.parents[0] == -1
    assert set(body.semantic.values()) <= SEMANTIC_LABELS
    assert set(body.semantic) <= set(body.joint_names)
    assert body.modelled_indices == list(range(body.num_joints))
    J = body.rest_joints(torch.zeros(3))[0]
    idx = {n: i for i, n in enumerate(body.joint_names)}
    assert J[idx["head"], 2] > J[idx["pelvis"], 2] > J[idx["l_foot"], 2]  # Z up
    assert J[idx["l_thigh"], 0] > 0 and J[idx["l_hand"], 0] > 0 and J[idx["r_hand"], 0] < 0  # left at +X
    V = body.rest_vertices(torch.zeros(3))[0]
    foot = body.weights[:, idx["l_foot"]] == 1
    assert V[foot, 1].min() < -0.1  # toes point to -Y: faces -Y
    assert 1.6 < V[:, 2].max() < 1.9 and V[:, 2].min() > -0.01  # metres, standing on z = 0
    # closed tubes with outward normals: positive enclosed volume
    F = body.faces()
    tri = V[F]
    vol = (tri[:, 0] * torch.linalg.cross(tri[:, 1], tri[:, 2], dim=-1)).sum() / 6
    assert vol > 0.01
    assert make_tiny_body(seed=1).template.shape == body.template.shape


def test_shape_dims_scale_height_and_width(body):
    zero = body.rest_vertices(torch.zeros(3))[0]
    tall = body.rest_vertices(torch.tensor([1.0, 0, 0]))[0]
    wide = body.rest_vertices(torch.tensor([0, 0, 1.0]))[0]
    assert float(tall[:, 2].max()) == pytest.approx(1.1 * float(zero[:, 2].max()), rel=1e-5)
    span = lambda v: float(v[:, 0].max() - v[:, 0].min())  # noqa: E731
    assert span(wide) == pytest.approx(1.1 * span(zero), rel=1e-5)
    # girth moves vertices but not joints
    g = torch.tensor([0, 1.0, 0])
    torch.testing.assert_close(body.rest_joints(g), body.rest_joints(torch.zeros(3)), atol=1e-6, rtol=0)
    assert not torch.allclose(body.rest_vertices(g), zero[None])


def test_rest_pose_gives_rest_vertices_and_joints(body):
    shape = torch.tensor([[0.0, 0.0, 0.0], [0.5, -1.0, 2.0]])
    out = body(shape, body.identity_pose(2), torch.zeros(2, 3))
    torch.testing.assert_close(out.vertices, body.rest_vertices(shape), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.joints, body.rest_joints(shape), atol=1e-6, rtol=0)
    assert torch.equal(out.world_rotations, body.identity_pose(2))
    t = torch.tensor([[0.3, -0.2, 0.1], [1.0, 2.0, 3.0]])
    moved = body(shape, body.identity_pose(2), t)
    torch.testing.assert_close(moved.vertices, out.vertices + t[:, None], atol=1e-6, rtol=0)
    torch.testing.assert_close(moved.joints, out.joints + t[:, None], atol=1e-6, rtol=0)


def test_90_degree_rotation_moves_child_as_predicted(body):
    idx = {n: i for i, n in enumerate(body.joint_names)}
    R = body.identity_pose(1)
    R[0, idx["l_forearm"]] = _rot([0, 0, 1], 90)  # elbow, about world Z
    R[0, idx["l_thigh"]] = _rot([1, 0, 0], 90)  # hip, about world X
    out = body(torch.zeros(1, 3), R, torch.zeros(1, 3))
    rest = body.rest_joints(torch.zeros(1, 3))[0]
    elbow, hand = rest[idx["l_forearm"]], rest[idx["l_hand"]]
    d = hand - elbow  # (0.25, 0, 0) -> Rz(90) -> (0, 0.25, 0)
    expect_hand = elbow + torch.stack([-d[1], d[0], d[2]])
    torch.testing.assert_close(out.joints[0, idx["l_hand"]], expect_hand, atol=1e-6, rtol=0)
    torch.testing.assert_close(expect_hand, torch.tensor([0.45, 0.25, 1.4]), atol=1e-6, rtol=0)
    hip, knee, ankle = rest[idx["l_thigh"]], rest[idx["l_shin"]], rest[idx["l_foot"]]
    # Rx(90): (x, y, z) -> (x, -z, y); the thigh points down (-Z), so it now points to +Y
    rx = lambda v: torch.stack([v[0], -v[2], v[1]])  # noqa: E731
    torch.testing.assert_close(out.joints[0, idx["l_shin"]], hip + rx(knee - hip), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.joints[0, idx["l_foot"]], hip + rx(ankle - hip), atol=1e-6, rtol=0)
    # untouched joints stay put; a vertex rigidly on the hand rotates with it
    torch.testing.assert_close(out.joints[0, idx["r_hand"]], rest[idx["r_hand"]], atol=1e-6, rtol=0)
    vi = int(torch.nonzero(body.weights[:, idx["l_hand"]] == 1)[0])
    v0 = body.rest_vertices(torch.zeros(3))[0, vi]
    dv = v0 - elbow
    torch.testing.assert_close(out.vertices[0, vi], elbow + torch.stack([-dv[1], dv[0], dv[2]]), atol=1e-6, rtol=0)
    assert torch.allclose(out.world_rotations[0, idx["l_hand"]], R[0, idx["l_forearm"]])


def test_gradcheck_vertices_wrt_axis_angle_and_shape(body):
    torch.manual_seed(0)
    J = body.num_joints
    aa = (0.3 * torch.randn(1, J, 3, dtype=torch.float64)).requires_grad_()
    beta = (0.5 * torch.randn(1, 3, dtype=torch.float64)).requires_grad_()
    trans = torch.randn(1, 3, dtype=torch.float64)

    def f(aa, beta):
        out = body(beta, axis_angle_to_rotmat(aa), trans)
        return out.vertices, out.joints

    assert torch.autograd.gradcheck(f, (aa, beta), fast_mode=True)
    assert f(aa, beta)[0].dtype == torch.float64


def test_shape_broadcasts_over_batch(body):
    torch.manual_seed(1)
    B = 4
    R = axis_angle_to_rotmat(0.4 * torch.randn(B, body.num_joints, 3))
    t = torch.randn(B, 3)
    beta = torch.randn(1, 3)
    a = body(beta, R, t)
    b = body(beta.expand(B, 3).clone(), R, t)
    c = body(beta[0], R, t)
    torch.testing.assert_close(a.vertices, b.vertices)
    torch.testing.assert_close(a.vertices, c.vertices)
    assert a.vertices.shape == (B, body.num_vertices, 3) and a.joints.shape == (B, body.num_joints, 3)
    single = body(beta, R[2:3], t[2:3])
    torch.testing.assert_close(single.vertices[0], a.vertices[2], atol=1e-6, rtol=0)


def test_invalid_inputs_raise(body):
    J = body.num_joints
    ok_R, ok_t, ok_s = body.identity_pose(2), torch.zeros(2, 3), torch.zeros(2, 3)
    with pytest.raises(PrimocapError, match="rotations"):
        body(ok_s, torch.eye(3).expand(2, J - 1, 3, 3), ok_t)
    with pytest.raises(PrimocapError, match="rotations"):
        body(ok_s, torch.zeros(2, J, 9), ok_t)
    with pytest.raises(PrimocapError, match="trans"):
        body(ok_s, ok_R, torch.zeros(3, 3))
    with pytest.raises(PrimocapError, match="shape"):
        body(torch.zeros(2, 4), ok_R, ok_t)
    with pytest.raises(PrimocapError, match="shape"):
        body(torch.zeros(3, 3), ok_R, ok_t)
    with pytest.raises(PrimocapError, match="shape"):
        body.rest_joints(torch.zeros(2, 2))


def test_constructor_validation_and_rest_joints_variant():
    tpl = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    faces = np.array([[0, 1, 2], [0, 3, 1]])
    w = np.array([[1, 0], [0, 1], [1, 0], [0, 1.0]])
    joints = np.array([[0, 0, 0], [0.5, 0, 0]])
    jdirs = np.zeros((2, 3, 1))
    jdirs[1, 0, 0] = 1.0
    sd = np.zeros((4, 3, 1))
    b = SyntheticBody(tpl, faces, w, [-1, 0], ["a", "b"], rest_joints=joints, joint_shapedirs=jdirs, shapedirs=sd)
    torch.testing.assert_close(b.rest_joints(torch.tensor([2.0]))[0, 1], torch.tensor([2.5, 0, 0]))
    R = b.identity_pose(1)
    R[0, 1] = _rot([0, 0, 1], 90)
    out = b(torch.zeros(1, 1), R, torch.zeros(1, 3))
    # vertex 1 (skinned to joint b at (0.5, 0, 0)) rotates about b: (1, 0, 0) -> (0.5, 0.5, 0)
    torch.testing.assert_close(out.vertices[0, 1], torch.tensor([0.5, 0.5, 0.0]), atol=1e-6, rtol=0)
    with pytest.raises(PrimocapError, match="sum to 1"):
        SyntheticBody(tpl, faces, w * 0.5, [-1, 0], ["a", "b"], rest_joints=joints)
    with pytest.raises(PrimocapError, match="parents"):
        SyntheticBody(tpl, faces, w, [-1, 1], ["a", "b"], rest_joints=joints)
    with pytest.raises(PrimocapError, match="exactly one"):
        SyntheticBody(tpl, faces, w, [-1, 0], ["a", "b"])
    with pytest.raises(PrimocapError, match="J_regressor"):
        SyntheticBody(tpl, faces, w, [-1, 0], ["a", "b"], J_regressor=np.ones((2, 3)))
    with pytest.raises(PrimocapError, match="face"):
        SyntheticBody(tpl, faces + 3, w, [-1, 0], ["a", "b"], rest_joints=joints)
    with pytest.raises(PrimocapError, match="modelled"):
        SyntheticBody(tpl, faces, w, [-1, 0], ["a", "b"], rest_joints=joints, modelled_joints=["c"])


def test_forward_is_fast(body):
    R = body.identity_pose(100)
    t = torch.zeros(100, 3)
    s = torch.zeros(1, 3)
    body(s, R, t)
    t0 = time.perf_counter()
    for _ in range(10):
        body(s, R, t)
    per_call = (time.perf_counter() - t0) / 10
    assert per_call < 0.05, f"forward of 100 frames took {per_call * 1e3:.1f} ms"

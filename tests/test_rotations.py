"""Rotation conventions (primocap.geometry.rotations): 6D = first two columns, Euler order,
axis-angle, rotation_between, slerp."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch

from primocap.geometry.rotations import (
    axis_angle_to_rotmat,
    euler_to_rotmat,
    mirror_x,
    rotation_between,
    rotmat_to_6d,
    rotmat_to_axis_angle,
    sixd_to_rotmat,
    slerp_rotmat,
)


def _assert_rotation(R: torch.Tensor, atol: float = 1e-5):
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=atol, rtol=0)


def test_mirror_x_is_the_rotation_seen_in_the_sagittal_mirror():
    """mirror_x(R) = M R M (M = diag(-1, 1, 1), written out): a rotation still, its own inverse,
    and it turns the mirror image of a point into the mirror image of the turned point."""
    g = torch.Generator().manual_seed(0)
    R = axis_angle_to_rotmat(torch.randn(4, 5, 3, generator=g, dtype=torch.float64))
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(mirror_x(R), M @ R @ M, atol=0, rtol=0)
    _assert_rotation(mirror_x(R))
    torch.testing.assert_close(mirror_x(mirror_x(R)), R, atol=0, rtol=0)
    x = torch.randn(4, 5, 3, 1, generator=g, dtype=torch.float64)
    torch.testing.assert_close(mirror_x(R) @ (M @ x), M @ (R @ x))


# -- 6D --------------------------------------------------------------------------------------


def test_6d_is_first_two_columns():
    torch.manual_seed(0)
    R = roma.random_rotmat(10)
    r6 = rotmat_to_6d(R)
    assert r6.shape == (10, 6)
    torch.testing.assert_close(r6, torch.cat([R[:, :, 0], R[:, :, 1]], dim=-1))
    # explicitly: columns, not rows (differs for a non-symmetric matrix)
    Rz = euler_to_rotmat(torch.tensor([30.0]), "Z")
    r6z = rotmat_to_6d(Rz)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    torch.testing.assert_close(r6z, torch.tensor([c, s, 0.0, -s, c, 0.0]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("shape", [(), (5,), (2, 3), (2, 1, 4)])
def test_6d_round_trip_any_leading_dims(shape):
    torch.manual_seed(1)
    n = int(np.prod(shape)) if shape else 1
    R = roma.random_rotmat(n).reshape(*shape, 3, 3)
    r6 = rotmat_to_6d(R)
    assert r6.shape == (*shape, 6)
    back = sixd_to_rotmat(r6)
    assert back.shape == (*shape, 3, 3)
    torch.testing.assert_close(back, R, atol=1e-5, rtol=0)


def test_6d_round_trip_float64_exact():
    torch.manual_seed(2)
    R = roma.random_rotmat(100, dtype=torch.float64)
    torch.testing.assert_close(sixd_to_rotmat(rotmat_to_6d(R)), R, atol=1e-12, rtol=0)


def test_gram_schmidt_orthonormal_for_random_inputs():
    torch.manual_seed(3)
    x = torch.randn(1000, 6, dtype=torch.float64) * 3
    a1, a2 = x[:, :3], x[:, 3:]
    cosang = (a1 * a2).sum(-1).abs() / (a1.norm(dim=-1) * a2.norm(dim=-1))
    x = x[cosang < 0.99]  # non-degenerate
    R = sixd_to_rotmat(x)
    _assert_rotation(R, atol=1e-10)
    # first column is the normalised first vector; second lies in span(a1, a2) on a2's side
    torch.testing.assert_close(R[..., 0], x[:, :3] / x[:, :3].norm(dim=-1, keepdim=True))
    assert ((R[..., 1] * x[:, 3:]).sum(-1) > 0).all()


def test_gram_schmidt_ignores_scale():
    torch.manual_seed(4)
    R = roma.random_rotmat(8, dtype=torch.float64)
    r6 = rotmat_to_6d(R)
    scaled = torch.cat([r6[:, :3] * 5.0, r6[:, 3:] * 0.2 + 0.7 * r6[:, :3]], dim=-1)
    torch.testing.assert_close(sixd_to_rotmat(scaled), R, atol=1e-10, rtol=0)


def test_sixd_to_rotmat_gradcheck():
    torch.manual_seed(5)
    x = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sixd_to_rotmat, (x,), eps=1e-6, atol=1e-6)


# -- Euler -----------------------------------------------------------------------------------


def _np_axis(angle_rad: float, axis: str) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    if axis == "X":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "Y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _np_euler(angles_deg, order: str) -> np.ndarray:
    R = np.eye(3)
    for a, ax in zip(angles_deg, order):
        R = R @ _np_axis(math.radians(a), ax)
    return R


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "ZYX", "YXZ", "X", "Y", "Z"])
def test_euler_against_naive_reference(order):
    rng = np.random.default_rng(6)
    angles = rng.uniform(-180, 180, (20, len(order)))
    R = euler_to_rotmat(torch.as_tensor(angles, dtype=torch.float64), order)
    assert R.shape == (20, 3, 3)
    ref = np.stack([_np_euler(a, order) for a in angles])
    np.testing.assert_allclose(R.numpy(), ref, atol=1e-12)
    _assert_rotation(R, atol=1e-10)


def test_euler_single_axis_values():
    R = euler_to_rotmat(torch.tensor([90.0], dtype=torch.float64), "Z")
    # Rz(90) takes +X to +Y (active rotation of column vectors)
    np.testing.assert_allclose((R @ torch.tensor([1.0, 0, 0], dtype=torch.float64)).numpy(), [0, 1, 0], atol=1e-12)
    R = euler_to_rotmat(torch.tensor([90.0], dtype=torch.float64), "X")
    np.testing.assert_allclose((R @ torch.tensor([0.0, 1, 0], dtype=torch.float64)).numpy(), [0, 0, 1], atol=1e-12)
    R = euler_to_rotmat(torch.tensor([90.0], dtype=torch.float64), "Y")
    np.testing.assert_allclose((R @ torch.tensor([0.0, 0, 1], dtype=torch.float64)).numpy(), [1, 0, 0], atol=1e-12)


def test_euler_lowercase_and_leading_dims():
    a = torch.randn(2, 3, 3, dtype=torch.float64) * 50
    R = euler_to_rotmat(a, "zxy")
    assert R.shape == (2, 3, 3, 3)
    torch.testing.assert_close(R, euler_to_rotmat(a, "ZXY"))


def test_euler_zero_is_identity():
    R = euler_to_rotmat(torch.zeros(4, 3), "ZXY")
    torch.testing.assert_close(R, torch.eye(3).expand(4, 3, 3))


def test_euler_bad_input():
    with pytest.raises(ValueError):
        euler_to_rotmat(torch.zeros(2), "ZXY")
    with pytest.raises(ValueError):
        euler_to_rotmat(torch.zeros(1), "W")


# -- axis-angle ------------------------------------------------------------------------------


def test_axis_angle_zero_is_identity():
    R = axis_angle_to_rotmat(torch.zeros(3, 3))
    torch.testing.assert_close(R, torch.eye(3).expand(3, 3, 3))
    torch.testing.assert_close(rotmat_to_axis_angle(torch.eye(3).expand(2, 3, 3)), torch.zeros(2, 3))


def test_axis_angle_differentiable_at_zero():
    v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R = axis_angle_to_rotmat(v)
    R.sum().backward()
    assert torch.isfinite(v.grad).all()


def test_axis_angle_round_trip():
    torch.manual_seed(7)
    axis = torch.nn.functional.normalize(torch.randn(200, 3, dtype=torch.float64), dim=-1)
    angle = torch.rand(200, 1, dtype=torch.float64) * (math.pi - 1e-3)
    v = axis * angle
    back = rotmat_to_axis_angle(axis_angle_to_rotmat(v))
    torch.testing.assert_close(back, v, atol=1e-8, rtol=0)
    assert (back.norm(dim=-1) <= math.pi + 1e-9).all()


def test_axis_angle_near_pi_and_small():
    axis = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.8]], dtype=torch.float64), dim=-1)
    for ang in (math.pi - 1e-6, math.pi, 1e-9, 1e-4):
        R = axis_angle_to_rotmat(axis * ang)
        back = rotmat_to_axis_angle(R)
        # near pi, v and -v give the same rotation: compare the rotations
        torch.testing.assert_close(axis_angle_to_rotmat(back), R, atol=1e-7, rtol=0)
        assert abs(float(back.norm()) - ang) < 1e-6


def test_axis_angle_matches_rodrigues():
    v = torch.tensor([0.2, -0.4, 1.1], dtype=torch.float64)
    th = float(v.norm())
    k = (v / th).numpy()
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ref = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K
    np.testing.assert_allclose(axis_angle_to_rotmat(v).numpy(), ref, atol=1e-12)


# -- rotation_between ------------------------------------------------------------------------


def _check_between(a, b, atol=1e-6):
    R = rotation_between(a, b)
    _assert_rotation(R, atol=atol)
    an = a / a.norm(dim=-1, keepdim=True)
    bn = b / b.norm(dim=-1, keepdim=True)
    torch.testing.assert_close((R @ an[..., None])[..., 0], bn, atol=atol, rtol=0)
    return R


def test_rotation_between_random():
    torch.manual_seed(8)
    a = torch.randn(100, 3, dtype=torch.float64)
    b = torch.randn(100, 3, dtype=torch.float64) * 3
    R = _check_between(a, b, atol=1e-9)
    # smallest rotation: its angle is the angle between the vectors
    ang = rotmat_to_axis_angle(R).norm(dim=-1)
    ref = torch.acos(torch.nn.functional.cosine_similarity(a, b, dim=-1).clamp(-1, 1))
    torch.testing.assert_close(ang, ref, atol=1e-7, rtol=0)


def test_rotation_between_parallel_is_identity():
    a = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    R = _check_between(a, a * 2.5)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-9, rtol=0)


@pytest.mark.parametrize("a", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.3, -0.2, 0.9], [-1.0, 0, 0]])
def test_rotation_between_antiparallel_is_half_turn(a):
    a = torch.tensor(a, dtype=torch.float64)
    R = _check_between(a, -a, atol=1e-9)
    assert abs(float(rotmat_to_axis_angle(R).norm()) - math.pi) < 1e-6
    # axis orthogonal to a
    axis = rotmat_to_axis_angle(R)
    assert abs(float((axis * a).sum())) < 1e-6


def test_rotation_between_float32_batch():
    torch.manual_seed(9)
    a = torch.randn(4, 5, 3)
    b = torch.randn(4, 5, 3)
    R = _check_between(a, b, atol=1e-5)
    assert R.shape == (4, 5, 3, 3)


# -- slerp -----------------------------------------------------------------------------------


def test_slerp_endpoints_and_midpoint():
    torch.manual_seed(10)
    R0 = roma.random_rotmat(50, dtype=torch.float64)
    # relative rotations with angle < pi (the half-angle is unambiguous)
    axis = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    ang = torch.rand(50, 1, dtype=torch.float64) * 3.0
    R1 = R0 @ axis_angle_to_rotmat(axis * ang)
    w = torch.zeros(50, dtype=torch.float64)
    torch.testing.assert_close(slerp_rotmat(R0, R1, w), R0, atol=1e-9, rtol=0)
    torch.testing.assert_close(slerp_rotmat(R0, R1, w + 1), R1, atol=1e-9, rtol=0)
    mid = slerp_rotmat(R0, R1, w + 0.5)
    torch.testing.assert_close(mid, R0 @ axis_angle_to_rotmat(axis * ang / 2), atol=1e-9, rtol=0)
    _assert_rotation(mid, atol=1e-9)
    # the midpoint is equidistant from both ends
    d0 = rotmat_to_axis_angle(mid.transpose(-1, -2) @ R0).norm(dim=-1)
    d1 = rotmat_to_axis_angle(mid.transpose(-1, -2) @ R1).norm(dim=-1)
    torch.testing.assert_close(d0, d1, atol=1e-8, rtol=0)


def test_turn_about_z_matches_a_loop():
    from primocap.geometry.rotations import rotation_z, turn_about_z

    g = torch.Generator().manual_seed(0)
    angle = torch.randn(3, generator=g, dtype=torch.float64)
    for shape in ((3, 3), (3, 4, 3), (3, 2, 5, 3)):
        x = torch.randn(*shape, generator=g, dtype=torch.float64)
        got = turn_about_z(x, angle)
        for b in range(3):
            want = (rotation_z(angle[b]) @ x[b].reshape(-1, 3).T).T.reshape(x[b].shape)
            torch.testing.assert_close(got[b], want)


def test_rotation_angle_and_angle_between():
    import roma

    from primocap.geometry.rotations import angle_between, rotation_angle

    g = torch.Generator().manual_seed(1)
    Ra = roma.rotvec_to_rotmat(torch.randn(50, 3, generator=g, dtype=torch.float64))
    Rb = roma.rotvec_to_rotmat(torch.randn(50, 3, generator=g, dtype=torch.float64))
    torch.testing.assert_close(rotation_angle(Ra, Rb), roma.rotmat_geodesic_distance(Ra, Rb))
    assert float(rotation_angle(Ra, Ra).max()) < 1e-6
    a = torch.tensor([0.1, 3.0, -3.0, 7.0, 0.0], dtype=torch.float64)
    b = torch.tensor([-0.1, -3.0, 3.0, 0.0, torch.pi], dtype=torch.float64)
    want = torch.tensor(
        [0.2, 2 * torch.pi - 6.0, 2 * torch.pi - 6.0, 7.0 - 2 * torch.pi, torch.pi], dtype=torch.float64
    )
    torch.testing.assert_close(angle_between(a, b), want)

import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from primocap.body import smpl as smpl_mod
from primocap.body.base import BodyModel
from primocap.body.smpl import JOINT_NAMES, SMPLBody, convert_to_npz, load_model_arrays, restricted_unpickle
from primocap.errors import PrimocapError
from primocap.geometry.rotations import axis_angle_to_rotmat

SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
V, J, F, S, P = 6890, 24, 13776, 10, 207


class Ch:
    """Fake chumpy.ch.Ch: pickles like the real one (class chumpy.ch.Ch + a state dict with 'x')."""

    def __init__(self, x):
        self.x = x
        self._dirty_vars = set()
        self._itr = None
        self._depends_on_deps = {}
        self._make_dense = False
        self._make_sparse = False


Ch.__module__ = "chumpy.ch"


def _fake_arrays(rng, V=V, J=J, F=F, S=S, parents=SMPL_PARENTS, dtype=np.float32):
    weights = rng.random((V, J)) ** 4
    weights /= weights.sum(1, keepdims=True)
    reg = np.zeros((J, V))
    for j in range(J):
        idx = rng.choice(V, 20, replace=False)
        reg[j, idx] = rng.random(20)
        reg[j] /= reg[j].sum()
    kt = np.stack([np.array(parents, dtype=np.int64) % 2**32, np.arange(J)]).astype(np.int64)
    return {
        "v_template": rng.normal(size=(V, 3)) * 0.3,
        "f": rng.integers(0, V, size=(F, 3)).astype(np.uint32),
        "J_regressor": reg,
        "weights": weights,
        "kintree_table": kt,
        "shapedirs": (rng.normal(size=(V, 3, S)) * 0.01).astype(dtype),
        "posedirs": (rng.normal(size=(V, 3, 9 * (J - 1))) * 0.01).astype(dtype),
    }


def _pickle_with_fake_chumpy(obj, path, protocol=2):
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")
    ch.Ch = Ch
    chumpy.ch = ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, ch
    try:
        with open(path, "wb") as f:
            pickle.dump(obj, f, protocol=protocol)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    assert "chumpy" not in sys.modules and "chumpy.ch" not in sys.modules


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    rng = np.random.default_rng(0)
    arrays = _fake_arrays(rng)
    d = tmp_path_factory.mktemp("smpl")
    npz = d / "SMPL_NEUTRAL.npz"
    np.savez(npz, **arrays)
    pkl_dict = dict(arrays)
    for k in ("v_template", "weights", "shapedirs", "posedirs"):
        pkl_dict[k] = Ch(arrays[k])
    pkl_dict["J_regressor"] = sp.csc_matrix(arrays["J_regressor"])
    pkl_dict["J_regressor_prior"] = sp.csc_matrix(arrays["J_regressor"])
    pkl_dict["bs_style"] = "lbs"
    pkl_dict["pose_training_info"] = {"a": 1}
    pkl = d / "basicmodel_m_lbs_10_207_0_v1.0.0.pkl"
    _pickle_with_fake_chumpy(pkl_dict, pkl)
    return types.SimpleNamespace(arrays=arrays, npz=npz, pkl=pkl, dir=d)


@pytest.fixture(scope="module")
def body(fake):
    return SMPLBody.from_file(fake.npz)


def _reference_smpl(a, betas, aa, trans):
    """Naive numpy SMPL (4x4 transforms, one vertex sum at a time) - independent of base.py."""
    Rs = axis_angle_to_rotmat(torch.tensor(aa, dtype=torch.float64)).numpy()
    v_shaped = a["v_template"] + a["shapedirs"].astype(np.float64) @ betas
    Jr = a["J_regressor"] @ v_shaped
    feat = np.concatenate([(Rs[j] - np.eye(3)).ravel() for j in range(1, len(Rs))])
    v_posed = v_shaped + a["posedirs"].astype(np.float64) @ feat
    T = []
    for j, p in enumerate(SMPL_PARENTS):
        local = np.eye(4)
        local[:3, :3] = Rs[j]
        local[:3, 3] = Jr[j] - (Jr[p] if p >= 0 else 0)
        T.append(local if p < 0 else T[p] @ local)
    A = []
    for j in range(len(T)):
        rest = np.eye(4)
        rest[:3, 3] = -Jr[j]
        A.append(T[j] @ rest)
    A = np.stack(A)
    blended = np.einsum("vj,jab->vab", a["weights"], A)
    verts = np.einsum("vab,vb->va", blended[:, :3, :3], v_posed) + blended[:, :3, 3] + trans
    joints = np.stack([t[:3, 3] for t in T]) + trans
    return verts, joints


def test_load_npz_metadata(body):
    assert isinstance(body, BodyModel)
    assert body.kind == "smpl" and body.body_id == "smpl-neutral"
    assert body.num_joints == 24 and body.joint_names == JOINT_NAMES["smpl"]
    assert body.joint_names[:3] == ["pelvis", "left_hip", "right_hip"] and body.joint_names[21] == "right_wrist"
    assert body.parents == SMPL_PARENTS
    assert body.shape_dim == 10 and body.num_vertices == V
    assert body.faces().shape == (F, 3) and body.faces().dtype == torch.long
    assert len(body.modelled_joints) == 20 and "left_foot" not in body.modelled_joints
    assert body.modelled_indices == [i for i in range(22) if i not in (10, 11)]
    assert body.semantic["spine3"] == "chest" and body.semantic["left_foot"] == "l_toe"
    assert body.semantic["right_shoulder"] == "r_upperarm"


def test_load_pkl_with_fake_chumpy_and_sparse_regressor(fake, body):
    assert "chumpy" not in sys.modules
    b = SMPLBody.from_file(fake.pkl)
    assert "chumpy" not in sys.modules
    assert b.body_id == "smpl-male"
    for name in ("v_template", "shapedirs_flat", "posedirs_flat", "J_regressor", "weights", "_faces"):
        assert torch.equal(getattr(b, name), getattr(body, name)), name
    assert b.parents == body.parents


def test_convert_pkl_to_npz(fake, body, tmp_path):
    out = convert_to_npz(fake.pkl, tmp_path / "smpl_male.npz")
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) >= set(smpl_mod.REQUIRED_KEYS)
    b = SMPLBody.from_file(out)
    assert b.body_id == "smpl-male"
    assert torch.equal(b.J_regressor, body.J_regressor)


def test_forward_shapes_and_rest_pose(fake, body):
    B = 3
    rng = np.random.default_rng(1)
    betas = rng.normal(size=(B, S))
    out = body(torch.tensor(betas, dtype=torch.float32), body.identity_pose(B), torch.zeros(B, 3))
    assert out.vertices.shape == (B, V, 3) and out.joints.shape == (B, J, 3)
    assert out.world_rotations.shape == (B, J, 3, 3)
    a = fake.arrays
    expect_v = a["v_template"][None] + np.einsum("vcs,bs->bvc", a["shapedirs"].astype(np.float64), betas)
    expect_j = np.einsum("jv,bvc->bjc", a["J_regressor"], expect_v)
    np.testing.assert_allclose(out.vertices.numpy(), expect_v, atol=2e-5)
    np.testing.assert_allclose(out.joints.numpy(), expect_j, atol=2e-5)
    np.testing.assert_allclose(body.rest_joints(torch.tensor(betas)).numpy(), expect_j, atol=1e-9)


def test_forward_matches_naive_smpl_with_pose_correctives(fake, body):
    rng = np.random.default_rng(2)
    betas = rng.normal(size=S)
    aa = rng.normal(size=(J, 3)) * 0.4
    trans = np.array([0.2, -0.1, 0.9])
    ev, ej = _reference_smpl(fake.arrays, betas, aa, trans)
    R = axis_angle_to_rotmat(torch.tensor(aa))[None]
    out = body(torch.tensor(betas)[None], R, torch.tensor(trans)[None])
    assert out.vertices.dtype == torch.float64
    np.testing.assert_allclose(out.joints[0].numpy(), ej, atol=1e-6)
    np.testing.assert_allclose(out.vertices[0].numpy(), ev, atol=1e-6)
    # the correctives matter: without them the result differs
    no_pd = SMPLBody({**fake.arrays, "posedirs": np.zeros_like(fake.arrays["posedirs"])})
    off = no_pd(torch.tensor(betas)[None], R, torch.tensor(trans)[None]).vertices
    assert (off - out.vertices).abs().max() > 1e-3


def test_missing_file_and_bad_files(tmp_path, fake):
    missing = tmp_path / "nope" / "SMPL_NEUTRAL.npz"
    with pytest.raises(PrimocapError, match="smpl.is.tue.mpg.de") as e:
        SMPLBody.from_file(missing)
    assert str(missing) in str(e.value) and "--body-path" in str(e.value)
    with pytest.raises(PrimocapError, match="expected a model file"):
        SMPLBody.from_file(tmp_path)
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"PK\x03\x04 this is not really a zip")
    with pytest.raises(PrimocapError, match="not a readable .npz") as e:
        SMPLBody.from_file(bad)
    assert str(bad) in str(e.value)
    txt = tmp_path / "model.obj"
    txt.write_text("v 0 0 0\n")
    with pytest.raises(PrimocapError, match=r"expected \.npz or \.pkl"):
        SMPLBody.from_file(txt)
    partial = tmp_path / "partial.npz"
    np.savez(partial, **{k: v for k, v in fake.arrays.items() if k not in ("posedirs", "J_regressor")})
    with pytest.raises(PrimocapError, match="missing keys") as e:
        SMPLBody.from_file(partial)
    assert "'J_regressor'" in str(e.value) and "'posedirs'" in str(e.value)
    trunc = tmp_path / "trunc.pkl"
    trunc.write_bytes(fake.pkl.read_bytes()[:1000])
    with pytest.raises(PrimocapError, match="cannot unpickle"):
        SMPLBody.from_file(trunc)


def test_bad_arguments(fake):
    with pytest.raises(PrimocapError, match="num_betas"):
        SMPLBody.from_file(fake.npz, num_betas=11)
    with pytest.raises(PrimocapError, match="smplh model has 52 joints"):
        SMPLBody.from_file(fake.npz, kind="smplh")
    with pytest.raises(PrimocapError, match="unknown SMPL kind"):
        SMPLBody.from_file(fake.npz, kind="mano")
    sparse = SMPLBody({**fake.arrays, "J_regressor": sp.csr_matrix(fake.arrays["J_regressor"])}, num_betas=2)
    assert torch.allclose(sparse.J_regressor, torch.tensor(fake.arrays["J_regressor"], dtype=torch.float32))
    bad = {**fake.arrays, "posedirs": fake.arrays["posedirs"][:, :, :200]}
    with pytest.raises(PrimocapError, match="posedirs"):
        SMPLBody(bad)
    b = SMPLBody(fake.arrays, num_betas=4)
    with pytest.raises(PrimocapError, match="shape"):
        b(torch.zeros(1, 10), b.identity_pose(1), torch.zeros(1, 3))
    with pytest.raises(PrimocapError, match="rotations"):
        b(torch.zeros(1, 4), torch.eye(3).expand(1, 22, 3, 3), torch.zeros(1, 3))


def test_smplh_and_smplx_kinds(tmp_path):
    rng = np.random.default_rng(3)
    smplh_parents = (
        SMPL_PARENTS[:22]
        + [20, 22, 23, 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35]
        + [21, 37, 38, 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50]
    )
    a = _fake_arrays(rng, V=200, J=52, F=100, S=16, parents=smplh_parents)
    path = tmp_path / "male" / "model.npz"
    path.parent.mkdir()
    np.savez(path, **a, gender=np.array("male"))
    b = SMPLBody.from_file(path, num_betas=16)
    assert b.kind == "smplh" and b.body_id == "smplh-male" and b.num_joints == 52
    assert b.joint_names[22] == "left_index1" and b.joint_names[-1] == "right_thumb3"
    out = b(torch.zeros(2, 16), b.identity_pose(2), torch.zeros(2, 3))
    assert out.vertices.shape == (2, 200, 3)

    smplx_parents = SMPL_PARENTS[:22] + [15, 15, 15] + [p + 3 if p >= 22 else p for p in smplh_parents[22:]]
    a = _fake_arrays(rng, V=150, J=55, F=80, S=400, parents=smplx_parents)
    a["shapedirs"][:, :, 300:] = 1e3  # expression directions must not leak into the shape
    path = tmp_path / "SMPLX_FEMALE.npz"
    np.savez(path, **a)
    b = SMPLBody.from_file(path, kind="smplx", num_betas=300)
    assert b.body_id == "smplx-female" and b.joint_names[22:25] == ["jaw", "left_eye_smplhf", "right_eye_smplhf"]
    assert b.rest_vertices(torch.ones(300)).abs().max() < 100
    a["shapedirs"] = a["shapedirs"][:, :, :20]  # old SMPL-X files: 10 shape + 10 expression
    np.savez(path, **a)
    assert SMPLBody.from_file(path, num_betas=10).shape_dim == 10
    with pytest.raises(PrimocapError, match="has 10 shape directions"):
        SMPLBody.from_file(path, num_betas=16)


# -- restricted unpickler ------------------------------------------------------------------


class _Evil:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


class _EvalEvil:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


def test_malicious_pickle_is_refused_and_not_executed(tmp_path, fake):
    marker = tmp_path / "pwned"
    payload = dict(fake.arrays)
    payload["posedirs"] = _Evil(f"touch {marker}")
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump(payload, f, protocol=2)
    with pytest.raises(PrimocapError, match=r"refusing to unpickle (posix|os|nt)\.system") as e:
        SMPLBody.from_file(path)
    assert str(path) in str(e.value)
    assert not marker.exists()
    for proto in (0, 2, 4):
        with pytest.raises(PrimocapError, match=r"refusing to unpickle (builtins|__builtin__)\.eval"):
            restricted_unpickle(pickle.dumps({"x": _EvalEvil()}, protocol=proto))
    # a dotted name cannot reach an attribute of an allowed global
    with pytest.raises(PrimocapError, match="refusing"):
        restricted_unpickle(b"\x80\x04\x95\x00\x00\x00\x00\x00\x00\x00\x00\x8c\x05numpy\x8c\x12ndarray.__reduce__\x93.")
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 1, 2, 5])
def test_restricted_unpickle_reads_numpy_chumpy_and_sparse(tmp_path, protocol):
    rng = np.random.default_rng(4)
    dense = rng.random((3, 5)) * (rng.random((3, 5)) > 0.5)
    obj = {
        "ch": Ch(np.arange(6.0).reshape(2, 3)),
        "csc": sp.csc_matrix(dense),
        "csr": sp.csr_matrix(dense),
        "coo": sp.coo_matrix(dense),
        "arr": np.arange(4, dtype=np.int32),
        "scalar": np.float64(2.5),
        "s": {1, 2},
        "name": "lbs",
    }
    path = tmp_path / "x.pkl"
    _pickle_with_fake_chumpy(obj, path, protocol=protocol)
    back = restricted_unpickle(path.read_bytes())
    np.testing.assert_array_equal(smpl_mod._to_array(back["ch"], "ch", path), np.arange(6.0).reshape(2, 3))
    for k in ("csc", "csr", "coo"):
        np.testing.assert_allclose(smpl_mod._to_array(back[k], k, path), dense)
    np.testing.assert_array_equal(back["arr"], np.arange(4, dtype=np.int32))
    assert back["scalar"] == 2.5 and back["s"] == {1, 2} and back["name"] == "lbs"


def test_legacy_python2_names_resolve():
    u = smpl_mod._RestrictedUnpickler(__import__("io").BytesIO(b""))
    assert u.find_class("numpy.core.multiarray", "_reconstruct") is not None
    assert u.find_class("copy_reg", "_reconstructor") is smpl_mod._safe_reconstructor
    assert u.find_class("__builtin__", "set") is set
    sparse = u.find_class("scipy.sparse.csc", "csc_matrix")
    assert issubclass(sparse, smpl_mod._SparseStandIn)
    assert issubclass(u.find_class("chumpy.reordering", "Select"), smpl_mod._ChumpyStandIn)
    with pytest.raises(PrimocapError, match="refusing"):
        smpl_mod._safe_reconstructor(Path, object, None)
    with pytest.raises(PrimocapError, match=r"refusing to unpickle subprocess\.Popen"):
        u.find_class("subprocess", "Popen")
    with pytest.raises(PrimocapError, match=r"refusing to unpickle scipy\.sparse\.load_npz"):
        u.find_class("scipy.sparse", "load_npz")


def test_chumpy_expression_without_x_is_reported(tmp_path):
    st = smpl_mod._standin(smpl_mod._ChumpyStandIn, "_chumpy_class", "chumpy.reordering", "Select")()
    st.__setstate__({"a": np.zeros(3), "idxs": np.arange(3)})
    with pytest.raises(PrimocapError, match="chumpy expression"):
        smpl_mod._to_array(st, "v_template", tmp_path / "m.pkl")


# -- real model file -----------------------------------------------------------------------


@pytest.mark.skipif(
    not os.environ.get("PRIMOCAP_SMPL_PATH"),
    reason="set PRIMOCAP_SMPL_PATH to an SMPL / SMPL-H / SMPL-X model file to run this test",
)
def test_real_model_file():
    path = Path(os.environ["PRIMOCAP_SMPL_PATH"])
    arrays = load_model_arrays(path)
    b = SMPLBody.from_file(path)
    assert b.num_joints in (24, 52, 55) and b.shape_dim == 10
    out = b(torch.zeros(1, 10), b.identity_pose(1), torch.zeros(1, 3))
    template = torch.tensor(arrays["v_template"], dtype=torch.float32)
    torch.testing.assert_close(out.vertices[0], template, atol=1e-5, rtol=0)
    # SMPL is Y-up natively: the rest body is about 1.2-2 m tall along Y
    extent = out.vertices[0].max(0).values - out.vertices[0].min(0).values
    assert 1.2 < float(extent[1]) < 2.2
    idx = {n: i for i, n in enumerate(b.joint_names)}
    assert out.joints[0, idx["head"], 1] > out.joints[0, idx["pelvis"], 1]
    assert out.joints[0, idx["left_shoulder"], 0] > out.joints[0, idx["right_shoulder"], 0]  # left at +X

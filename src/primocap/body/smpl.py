"""SMPL, SMPL-H and SMPL-X from model files the user downloads and points primocap at.

primocap ships no SMPL data (the models are under a non-commercial licence): get them from
smpl.is.tue.mpg.de (SMPL), mano.is.tue.mpg.de (SMPL-H, e.g. AMASS's ``smplh/<gender>/model.npz``)
or smpl-x.is.tue.mpg.de (SMPL-X) and pass the file with ``--body-path``. Nothing is loaded
until then, and no SMPL package is needed: this module reads the files itself.

File formats
------------
``.npz`` is preferred. It is read with ``np.load(allow_pickle=False)``, which can only produce
plain numeric arrays, so a model file cannot run code.

``.pkl`` (the official SMPL / MANO releases) is a Python pickle, and unpickling can call any
importable function: a hostile ``.pkl`` could run arbitrary commands. These pickles also refer
to ``chumpy`` (an unmaintained autodiff package) and ``scipy.sparse``. We therefore unpickle
with a restricted :class:`pickle.Unpickler` whose ``find_class`` only resolves an allow-list:
numpy's array/dtype/scalar reconstructors, ``copyreg`` reconstruction of our own stand-ins,
``set``/``frozenset``, ``chumpy.*`` classes (mapped to an inert stand-in that keeps the pickled
state; a plain ``chumpy.Ch`` stores its array under ``'x'``) and ``scipy.sparse`` csc/csr/coo
matrices (mapped to a stand-in converted to a dense array with numpy). Any other global is
refused with ``PrimocapError("refusing to unpickle <module>.<name>")`` before anything is
called. Convert a ``.pkl`` to ``.npz`` once (:func:`convert_to_npz`) to skip all of this.

Keys used: ``v_template (V, 3)``, ``f (F, 3)``, ``J_regressor (J, V)`` (dense or sparse),
``weights (V, J)``, ``kintree_table (2, J)`` (parents in row 0; root ``4294967295`` or ``-1``),
``shapedirs (V, 3, S)`` (SMPL-X: shape part then expression part; only the shape part is used)
and ``posedirs (V, 3, 9 (J - 1))`` (pose-corrective blendshapes, applied as in SMPL).

Frame: **no rotation is added inside the model.** SMPL's template is Y-up and faces +Z, while
primocap's world is Z-up. AMASS global orientations (``poses[:, :3]``) already contain the
Y-up -> Z-up turn, so AMASS poses fed unchanged to :class:`SMPLBody` give Z-up bodies. The rest
pose (identity rotations) of an SMPL body is therefore Y-up; a caller who wants an upright
SMPL rest pose in primocap's world puts ``R_x(+90 deg)`` into the root rotation.
"""

from __future__ import annotations

import importlib
import io
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from primocap.body.base import BodyModel, BodyOutput, forward_kinematics, lbs, linear_blend
from primocap.errors import PrimocapError

DOWNLOAD_HINT = (
    "download SMPL from smpl.is.tue.mpg.de, SMPL-H from mano.is.tue.mpg.de or SMPL-X from "
    "smpl-x.is.tue.mpg.de, and pass the model file (.npz or .pkl) with --body-path"
)

REQUIRED_KEYS = ("v_template", "f", "J_regressor", "weights", "kintree_table", "shapedirs", "posedirs")

# -- joint names ---------------------------------------------------------------------------

SMPL_BODY_JOINTS = [
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
]
_FINGERS = [f"{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)]
_HANDS = [f"left_{f}" for f in _FINGERS] + [f"right_{f}" for f in _FINGERS]

JOINT_NAMES = {
    "smpl": SMPL_BODY_JOINTS + ["left_hand", "right_hand"],
    "smplh": SMPL_BODY_JOINTS + _HANDS,
    "smplx": SMPL_BODY_JOINTS + ["jaw", "left_eye_smplhf", "right_eye_smplhf"] + _HANDS,
}
KIND_BY_NUM_JOINTS = {len(v): k for k, v in JOINT_NAMES.items()}  # 24, 52, 55

SEMANTIC = {
    "pelvis": "pelvis",
    "spine1": "spine_low",
    "spine2": "spine_mid",
    "spine3": "chest",
    "neck": "neck",
    "head": "head",
    "left_collar": "l_collar",
    "left_shoulder": "l_upperarm",
    "left_elbow": "l_forearm",
    "left_wrist": "l_hand",
    "left_hip": "l_thigh",
    "left_knee": "l_shin",
    "left_ankle": "l_foot",
    "left_foot": "l_toe",
    "right_collar": "r_collar",
    "right_shoulder": "r_upperarm",
    "right_elbow": "r_forearm",
    "right_wrist": "r_hand",
    "right_hip": "r_thigh",
    "right_knee": "r_shin",
    "right_ankle": "r_foot",
    "right_foot": "r_toe",
}

# The paper's 20 joints (pelvis included): the 22 body joints minus the toe joints.
MODELLED_JOINTS = [n for n in SMPL_BODY_JOINTS if n not in ("left_foot", "right_foot")]

# SMPL-X stores 300 shape then 100 expression directions; older files 10 + 10.
_SMPLX_SHAPE_SPACE = 300


# -- restricted unpickling -------------------------------------------------------------------


class _ChumpyStandIn:
    """Inert stand-in for a pickled chumpy object: keeps the pickled state, runs nothing."""

    _chumpy_class = "chumpy.ch.Ch"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __setstate__(self, state):
        self.state = state


class _SparseStandIn:
    """Inert stand-in for a pickled scipy.sparse matrix; converted to dense with numpy."""

    _sparse_class = "csc_matrix"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __setstate__(self, state):
        self.state = state


_STANDIN_CACHE: dict[tuple[str, str], type] = {}


def _standin(base: type, attr: str, module: str, name: str) -> type:
    key = (module, name)
    if key not in _STANDIN_CACHE:
        _STANDIN_CACHE[key] = type(f"_StandIn_{name}", (base,), {attr: f"{module}.{name}"})
    return _STANDIN_CACHE[key]


def _safe_reconstructor(cls, base, state):
    """``copyreg._reconstructor`` restricted to our stand-ins (protocol 0/1 pickles)."""
    if not (isinstance(cls, type) and issubclass(cls, (_ChumpyStandIn, _SparseStandIn))):
        raise PrimocapError(f"refusing to reconstruct {cls!r} from a pickle")
    if base is not object:
        raise PrimocapError(f"refusing to reconstruct {cls.__name__} on base {base!r}")
    return object.__new__(cls)


def _numpy_globals() -> dict[tuple[str, str], object]:
    try:
        mm = importlib.import_module("numpy._core.multiarray")
        num = importlib.import_module("numpy._core.numeric")
    except ImportError:  # numpy < 2
        mm = importlib.import_module("numpy.core.multiarray")
        num = importlib.import_module("numpy.core.numeric")
    out: dict[tuple[str, str], object] = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(mod, "_reconstruct")] = mm._reconstruct
        out[(mod, "scalar")] = mm.scalar
    if hasattr(num, "_frombuffer"):
        for mod in ("numpy.core.numeric", "numpy._core.numeric"):
            out[(mod, "_frombuffer")] = num._frombuffer
    out[("numpy", "ndarray")] = np.ndarray
    out[("numpy", "dtype")] = np.dtype
    return out


_SPARSE_MODULES = re.compile(r"^scipy\.sparse(\.(_?csc|_?csr|_?coo|_?compressed|_?base))?$")
_SPARSE_NAMES = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only an allow-list of globals (see the module doc)."""

    _numpy = None

    def find_class(self, module: str, name: str):
        if _RestrictedUnpickler._numpy is None:
            _RestrictedUnpickler._numpy = _numpy_globals()
        hit = _RestrictedUnpickler._numpy.get((module, name))
        if hit is not None:
            return hit
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _safe_reconstructor
        if module in ("__builtin__", "builtins") and name in ("set", "frozenset", "object"):
            return {"set": set, "frozenset": frozenset, "object": object}[name]
        if module in ("_codecs", "codecs") and name == "encode":  # bytes in protocol-2 py3 pickles
            import codecs

            return codecs.encode
        if module == "chumpy" or module.startswith("chumpy."):
            return _standin(_ChumpyStandIn, "_chumpy_class", module, name)
        if _SPARSE_MODULES.match(module) and name in _SPARSE_NAMES:
            return _standin(_SparseStandIn, "_sparse_class", module, name)
        raise PrimocapError(f"refusing to unpickle {module}.{name}")


def _sparse_to_dense(obj: _SparseStandIn) -> np.ndarray:
    st = obj.state if isinstance(getattr(obj, "state", None), dict) else {}
    shape = st.get("_shape", st.get("shape"))
    if shape is None:
        raise PrimocapError(f"pickled {obj._sparse_class} has no shape")
    try:
        return _sparse_state_to_dense(obj._sparse_class, st, shape)
    except (KeyError, ValueError, IndexError, TypeError) as e:
        raise PrimocapError(f"cannot read pickled {obj._sparse_class}: {type(e).__name__}: {e}") from e


def _sparse_state_to_dense(cls_name: str, st: dict, shape) -> np.ndarray:
    rows, cols = (int(s) for s in shape)
    cls_name = cls_name.rsplit(".", 1)[-1]
    data = np.asarray(st.get("data"))
    out = np.zeros((rows, cols), dtype=np.float64)
    if "coo" in cls_name:
        if "coords" in st:  # scipy >= 1.13
            r, c = (np.asarray(x) for x in st["coords"])
        else:
            r, c = np.asarray(st["row"]), np.asarray(st["col"])
        np.add.at(out, (r, c), data)
        return out
    indices, indptr = np.asarray(st["indices"]), np.asarray(st["indptr"])
    major = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
    if "csc" in cls_name:
        np.add.at(out, (indices, major), data)
    else:
        np.add.at(out, (major, indices), data)
    return out


def _to_array(value, key: str, path) -> np.ndarray:
    if isinstance(value, _ChumpyStandIn):
        st = getattr(value, "state", None)
        if isinstance(st, dict) and "x" in st:
            return _to_array(st["x"], key, path)
        raise PrimocapError(
            f"key {key!r} is a chumpy expression ({value._chumpy_class}) that cannot be evaluated without chumpy",
            path=path,
            hint="convert the model to .npz with chumpy installed, e.g. with smplx's tools",
        )
    if isinstance(value, _SparseStandIn):
        return _sparse_to_dense(value)
    try:
        arr = np.asarray(value)
    except Exception as e:  # noqa: BLE001 - report any conversion failure the same way
        raise PrimocapError(f"key {key!r} is not an array ({type(value).__name__}): {e}", path=path) from e
    if arr.dtype == object:
        raise PrimocapError(f"key {key!r} is not a numeric array ({type(value).__name__})", path=path)
    return arr


def restricted_unpickle(data: bytes):
    """Unpickle ``data`` with the allow-list of this module (raises PrimocapError otherwise)."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except PrimocapError:
        raise
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise PrimocapError(f"cannot unpickle: {type(e).__name__}: {e}") from e


def load_model_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Read the model arrays of an SMPL-family ``.npz`` or ``.pkl`` file.

    Returns the :data:`REQUIRED_KEYS` as numpy arrays (``J_regressor`` dense), plus ``gender``
    (a str) when the file has one. Raises PrimocapError for a missing, unreadable or
    incomplete file.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a directory, expected a model file" if path.is_dir() else "SMPL model file not found"
        raise PrimocapError(what, path=path, hint=DOWNLOAD_HINT)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            src = np.load(path, allow_pickle=False)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise PrimocapError(f"not a readable .npz file ({e})", path=path, hint=DOWNLOAD_HINT) from e
        if not isinstance(src, Mapping) and not hasattr(src, "files"):
            raise PrimocapError("expected an .npz archive of model arrays, got a single array", path=path)
        keys = set(src.files)
        getter = src.__getitem__
    elif suffix == ".pkl":
        try:
            raw = path.read_bytes()
        except OSError as e:
            raise PrimocapError(f"cannot read ({e})", path=path) from e
        try:
            obj = restricted_unpickle(raw)
        except PrimocapError as e:
            raise PrimocapError(str(e), path=path, hint="convert the model to .npz") from e
        if not isinstance(obj, dict):
            raise PrimocapError(f"expected a pickled dict of model arrays, got {type(obj).__name__}", path=path)
        keys = set(obj)
        getter = obj.__getitem__
    else:
        raise PrimocapError(f"unknown model file type {suffix!r}, expected .npz or .pkl", path=path, hint=DOWNLOAD_HINT)

    missing = [k for k in REQUIRED_KEYS if k not in keys]
    if missing:
        raise PrimocapError(
            f"not an SMPL-family model: missing keys {missing} (has {sorted(map(str, keys))})", path=path
        )
    out: dict[str, np.ndarray] = {}
    for k in REQUIRED_KEYS:
        try:
            out[k] = _to_array(getter(k), k, path)
        except PrimocapError:
            raise
        except Exception as e:  # noqa: BLE001 - e.g. a corrupt zip member, an object array
            raise PrimocapError(f"cannot read key {k!r}: {type(e).__name__}: {e}", path=path) from e
    if "gender" in keys:
        try:
            g = getter("gender")
            g = np.asarray(g).item() if not isinstance(g, str | bytes) else g
            out["gender"] = (g.decode("latin1") if isinstance(g, bytes) else str(g)).strip().lower()
        except Exception:  # noqa: BLE001 - gender is cosmetic; fall back to the file name
            pass
    if suffix == ".npz":
        src.close()
    return out


def convert_to_npz(src: str | Path, dst: str | Path) -> Path:
    """Write the model arrays of ``src`` (.pkl or .npz) to an ``.npz`` that needs no pickle."""
    arrays = load_model_arrays(src)
    dst = Path(dst)
    np.savez(dst, **{k: (np.array(v) if k == "gender" else v) for k, v in arrays.items()})
    return dst


def _gender_from_path(path: Path) -> str:
    for part in (path.stem, path.parent.name):
        tokens = set(re.split(r"[^a-z0-9]+", part.lower()))
        if "neutral" in tokens:
            return "neutral"
        if tokens & {"female", "f"}:
            return "female"
        if tokens & {"male", "m"}:
            return "male"
    return "unknown"


# -- the model ---------------------------------------------------------------------------------


class SMPLBody(BodyModel):
    """SMPL (24 joints), SMPL-H (52) or SMPL-X (55) body, posed with pose correctives + LBS.

    Build it with :meth:`from_file`. The SMPL-X jaw/eyes/hands and the SMPL-H hands are driven
    like any other joint; the expression space of SMPL-X is not used (neutral expression).
    See the module doc for the frame convention (the model adds no rotation).

    Args:
        arrays: the model arrays (see :func:`load_model_arrays`).
        kind: ``"smpl"``, ``"smplh"``, ``"smplx"`` or ``"auto"`` (from the joint count).
        num_betas: S, how many shape directions to use.
        body_id: identifier (default ``"<kind>-<gender>"``).
        path: the source file, for messages.
    """

    def __init__(
        self,
        arrays: Mapping[str, np.ndarray],
        kind: str = "auto",
        num_betas: int = 10,
        body_id: str | None = None,
        path: str | Path | None = None,
    ):
        super().__init__()
        missing = [k for k in REQUIRED_KEYS if k not in arrays]
        if missing:
            raise PrimocapError(f"not an SMPL-family model: missing keys {missing}", path=path)
        a = {k: arrays[k] if hasattr(arrays[k], "toarray") else np.asarray(arrays[k]) for k in REQUIRED_KEYS}
        v_template = a["v_template"].astype(np.float64)
        if v_template.ndim != 2 or v_template.shape[1] != 3:
            raise PrimocapError(f"v_template must be (V, 3), got {v_template.shape}", path=path)
        V = v_template.shape[0]
        kt = a["kintree_table"]
        if kt.ndim != 2 or kt.shape[0] != 2:
            raise PrimocapError(f"kintree_table must be (2, J), got {kt.shape}", path=path)
        J = kt.shape[1]
        parents = [int(p) for p in kt[0].astype(np.int64)]
        parents = [-1 if (p < 0 or p >= 2**31) else p for p in parents]
        if parents[0] != -1 or any(not (0 <= parents[j] < j) for j in range(1, J)):
            raise PrimocapError(f"kintree_table parents must be listed before children, got {parents}", path=path)

        if kind == "auto":
            if J not in KIND_BY_NUM_JOINTS:
                raise PrimocapError(
                    f"cannot tell the model kind from {J} joints (SMPL 24, SMPL-H 52, SMPL-X 55)", path=path
                )
            kind = KIND_BY_NUM_JOINTS[J]
        if kind not in JOINT_NAMES:
            raise PrimocapError(f"unknown SMPL kind {kind!r}, expected smpl, smplh, smplx or auto")
        if len(JOINT_NAMES[kind]) != J:
            raise PrimocapError(f"a {kind} model has {len(JOINT_NAMES[kind])} joints, this file has {J}", path=path)

        faces = a["f"].astype(np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (faces.min() < 0 or faces.max() >= V)):
            raise PrimocapError(f"f must be (F, 3) indices into {V} vertices, got {faces.shape}", path=path)
        reg = a["J_regressor"]
        if hasattr(reg, "toarray"):
            reg = reg.toarray()
        reg = np.asarray(reg, dtype=np.float64)
        if reg.shape != (J, V):
            raise PrimocapError(f"J_regressor must be ({J}, {V}), got {reg.shape}", path=path)
        weights = a["weights"].astype(np.float64)
        if weights.shape != (V, J):
            raise PrimocapError(f"weights must be ({V}, {J}), got {weights.shape}", path=path)
        shapedirs = a["shapedirs"].astype(np.float64)
        if shapedirs.ndim != 3 or shapedirs.shape[:2] != (V, 3):
            raise PrimocapError(f"shapedirs must be ({V}, 3, S), got {shapedirs.shape}", path=path)
        total = shapedirs.shape[2]
        if kind == "smplx":
            available = _SMPLX_SHAPE_SPACE if total >= _SMPLX_SHAPE_SPACE + 100 else min(10, total)
        else:
            available = total
        if not (0 < num_betas <= available):
            raise PrimocapError(
                f"num_betas={num_betas}, but this {kind} model has {available} shape directions", path=path
            )
        posedirs = a["posedirs"].astype(np.float64)
        P = 9 * (J - 1)
        if posedirs.shape != (V, 3, P):
            raise PrimocapError(f"posedirs must be ({V}, 3, {P}), got {posedirs.shape}", path=path)
        checked = {
            "v_template": v_template,
            "weights": weights,
            "shapedirs": shapedirs,
            "posedirs": posedirs,
            "J_regressor": reg,
        }
        for k, arr in checked.items():
            if not np.isfinite(arr).all():
                raise PrimocapError(f"{k} contains NaN or infinite values", path=path)

        gender = arrays.get("gender") if hasattr(arrays, "get") else None
        if not isinstance(gender, str) or not gender:
            gender = _gender_from_path(Path(path)) if path is not None else "unknown"
        self.kind = kind
        self.gender = gender
        self.path = None if path is None else str(path)
        self.body_id = body_id or f"{kind}-{gender}"
        self.joint_names = list(JOINT_NAMES[kind])
        self.parents = parents
        self.modelled_joints = list(MODELLED_JOINTS)
        self.shape_dim = num_betas
        self.semantic = dict(SEMANTIC)

        f32 = torch.float32
        sd = shapedirs[:, :, :num_betas]
        sd_flat = sd.reshape(V * 3, num_betas).T.copy()  # (S, 3V)
        pd_flat = posedirs.reshape(V * 3, P).T.copy()  # (P, 3V), P index = 9 (j - 1) + 3 row + col
        self.register_buffer("v_template", torch.tensor(v_template, dtype=f32), persistent=False)
        self.register_buffer("shapedirs_flat", torch.tensor(sd_flat, dtype=f32), persistent=False)
        self.register_buffer("posedirs_flat", torch.tensor(pd_flat, dtype=f32), persistent=False)
        self.register_buffer("J_regressor", torch.tensor(reg, dtype=f32), persistent=False)
        self.register_buffer("weights", torch.tensor(weights, dtype=f32), persistent=False)
        self.register_buffer("_faces", torch.tensor(faces, dtype=torch.long), persistent=False)
        # Joints are linear in the shape: J = J_reg v_template + (J_reg shapedirs) beta.
        self.register_buffer("joint_template", torch.tensor(reg @ v_template, dtype=f32), persistent=False)
        jd = np.einsum("jv,vcs->jcs", reg, sd).reshape(J * 3, num_betas).T.copy()
        self.register_buffer("joint_shapedirs_flat", torch.tensor(jd, dtype=f32), persistent=False)

    @classmethod
    def from_file(cls, path: str | Path, kind: str = "auto", num_betas: int = 10) -> SMPLBody:
        """Load an SMPL / SMPL-H / SMPL-X model file (``.npz`` preferred, or the official ``.pkl``)."""
        if kind not in (*JOINT_NAMES, "auto"):
            raise PrimocapError(f"unknown SMPL kind {kind!r}, expected smpl, smplh, smplx or auto")
        return cls(load_model_arrays(path), kind=kind, num_betas=num_betas, path=path)

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    def faces(self) -> torch.Tensor:
        return self._faces

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) or (S,) betas -> (B, V, 3) shaped rest vertices (no pose correctives)."""
        return linear_blend(self.v_template, self.shapedirs_flat, self._shape_batch(shape))

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) or (S,) betas -> (B, J, 3) rest joints, ``J_regressor @ rest_vertices``."""
        return linear_blend(self.joint_template, self.joint_shapedirs_flat, self._shape_batch(shape))

    def forward(self, shape: torch.Tensor, rotations: torch.Tensor, trans: torch.Tensor) -> BodyOutput:
        shape, rotations, trans = self.check_inputs(shape, rotations, trans)
        d = rotations.dtype
        B = rotations.shape[0]
        shape = shape.to(d)
        v_shaped = self.rest_vertices(shape)
        rest_j = self.rest_joints(shape)
        eye = torch.eye(3, dtype=d, device=rotations.device)
        pose_feature = (rotations[:, 1:] - eye).reshape(B, -1)
        v_posed = v_shaped + (pose_feature @ self.posedirs_flat.to(d)).view(B, -1, 3)
        joints, G = forward_kinematics(self.parents, rotations, rest_j, trans.to(d))
        verts = lbs(v_posed, self.weights.to(d), rest_j, joints, G)
        return BodyOutput(vertices=verts, joints=joints, world_rotations=G)

"""Retargeting a BVH skeleton onto a body model's rig.

Method (rotation transfer with a per-bone alignment fitted on the clip):

1. Joints are matched through semantic labels (:mod:`primocap.data.jointmaps`): a built-in
   map, a user map, or automatic matching.
2. The source world is turned into primocap's (Z up) by a fixed axis change ``C`` found from
   the data (the mean pelvis->head direction, snapped to a signed axis; Y for most BVH files).
3. For every matched target joint a *positional* world rotation is built per frame from the
   source joint positions: the pelvis from the hip axis (right -> left thigh) and the trunk
   direction (hips' midpoint -> chest), which every skeleton places alike, so that a person
   standing upright gets an upright pelvis from any source (the vectors to the pelvis'
   own children depend on where each skeleton puts its lower-back joint); the chest by Kabsch
   on the vectors to its matched descendants, limbs by the smallest swing from their parent's rotation onto the source bone
   direction. It fixes bone directions but not twist. Where the source vectors to the matched
   descendants are collinear (CMU skeletons put the collars at the neck, or at the chest joint
   itself), the matched joints one step further down each branch are used, and if those are
   collinear too, the swing; a Kabsch fit on collinear vectors leaves the twist arbitrary.
4. The source's own rotations carry the twist: the target world rotation is
   ``G_j(t) = C Gs_j(t) C^T B_j``, where the constant alignment ``B_j`` (the per-bone rest-pose
   alignment, source rest pose as written in the file against the target rig's rest pose) is
   the rotation closest, over the clip, to the positional rotations of step 3 (orthogonal
   Procrustes). This absorbs T-pose vs A-pose, foreign bone axes (e.g. Bandai Namco's rest pose
   with every bone along X) and antiparallel rest bones, without guessing.
5. Unmatched target joints, and the body's ``passive_labels`` (joints only some skeletons
   have), keep their rest pose relative to their parent; the root translation
   is the source pelvis trajectory scaled by the leg-length ratio; the body's height is
   estimated from the source leg length; finally the motion is shifted vertically so the
   feet touch the ground (z = 0).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from primocap.body.base import BodyModel
from primocap.data import jointmaps
from primocap.data.motion import Motion
from primocap.errors import PrimocapError
from primocap.geometry.rotations import rotation_between

#: file unit -> metres, and the plausible range of a standing height in that unit
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.056444}
_HEIGHT_RANGES = [("cmu", 14, 40), ("inch", 40, 102), ("cm", 102, 300), ("mm", 800, 3000), ("m", 0.6, 3.0)]
LEG_TO_HEIGHT = 2.1  # standing height ~= 2.1 x (hip->knee->ankle) for adults


@dataclass
class RetargetReport:
    map_name: str
    mapping: dict[str, str]
    units: str
    scale_to_m: float
    up_axis: str
    source_leg_m: float
    target_leg_m: float
    height_m: float
    log: list[str] = field(default_factory=list)
    calibration_frames: int = 0
    """Leading frames of the file left out as its calibration pose (:meth:`Bvh.calibration_frames`)."""


def resolve_map(names, parents, offsets, joint_map=None, target_semantic=None):
    """-> (mapping source name -> label, map name, log lines)."""
    if isinstance(joint_map, dict):  # {source joint: semantic label}, e.g. a body model's own labels
        m = {k: v for k, v in joint_map.items() if k in names}
        bad = sorted(v for v in m.values() if v not in jointmaps.SEMANTIC_LABELS)
        miss = jointmaps.missing_required(m)
        if bad or miss:
            raise PrimocapError(
                f"joint map: unknown labels {bad}" if bad else f"joint map lacks required labels {', '.join(miss)}"
            )
        return m, "given", []
    if joint_map is not None and str(joint_map) in jointmaps.BUILTIN_MAPS:
        m = jointmaps.apply_builtin_map(names, str(joint_map))
        miss = jointmaps.missing_required(m)
        if miss:
            raise PrimocapError(f"built-in joint map {joint_map!r} does not fit: no joint for {', '.join(miss)}")
        return m, str(joint_map), []
    if joint_map is not None:
        m = jointmaps.load_map_file(joint_map, names, target_semantic)
        miss = jointmaps.missing_required(m)
        if miss:
            raise PrimocapError(f"joint map lacks required labels {', '.join(miss)}", joint_map)
        return m, f"file:{joint_map}", []
    name, m = jointmaps.choose_builtin_map(names)
    if name is not None:
        return m, name, []
    m, log = jointmaps.auto_map(names, parents, offsets)
    return m, "auto", log


def detect_units(leg_length_units: float) -> str:
    """Guess the file's length unit from the leg length (hip->knee->ankle) in file units."""
    h = leg_length_units * LEG_TO_HEIGHT
    for unit, lo, hi in _HEIGHT_RANGES:
        if lo <= h < hi:
            return unit
    raise PrimocapError(
        f"cannot tell the length unit: the skeleton would be {h:.3g} units tall",
        hint="pass --units m|cm|mm|inch|cmu",
    )


def _snap_axis(v: np.ndarray) -> tuple[np.ndarray, str]:
    k = int(np.argmax(np.abs(v)))
    out = np.zeros(3)
    out[k] = np.sign(v[k]) or 1.0
    return out, ("+" if out[k] > 0 else "-") + "XYZ"[k]


def _kabsch(U: torch.Tensor, V: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Rotations R (F,3,3) minimising sum_k w_k |R u_k - v_k(t)|^2; U (k,3), V (F,k,3)."""
    M = torch.einsum("k,fki,kj->fij", w, V, U)
    W, _, Xt = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(W @ Xt))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return W @ D @ Xt


def _procrustes(M: torch.Tensor) -> torch.Tensor:
    W, _, Xt = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(W @ Xt))
    D = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    return W @ D @ Xt


def _unit(x, eps=1e-9):
    return x / x.norm(dim=-1, keepdim=True).clamp_min(eps)


def retarget_bvh(bvh, body: BodyModel, **kwargs) -> Motion:
    """Retarget a parsed BVH (see :func:`_retarget_bvh` for the arguments); errors name the file."""
    try:
        return _retarget_bvh(bvh, body, **kwargs)
    except PrimocapError as e:
        if e.path is None:
            raise PrimocapError(str(e), bvh.path) from None
        raise


def _retarget_bvh(
    bvh,
    body: BodyModel,
    joint_map: str | Path | None = None,
    units: str = "auto",
    up: str = "auto",
    ground: bool = True,
    licence: str = "unknown",
    shape: torch.Tensor | None = None,
    drop_calibration: bool = True,
) -> Motion:
    """Retarget a parsed BVH (:class:`primocap.data.bvh.Bvh`) onto ``body``.

    Args:
        bvh: the parsed file.
        body: target body model (its ``semantic`` labels drive the matching).
        joint_map: a built-in map name, a JSON map file, a dict {source joint: semantic label},
            or None (choose / match automatically).
        units: "auto" or one of :data:`UNITS` (only used for the height estimate).
        up: "auto" or a signed axis of the file such as "+Y".
        ground: shift the motion so that the lowest point of the body touches z = 0.
        licence: licence tag stored with the motion.
        shape: (S,) body shape to use instead of the height estimate.
        drop_calibration: leave out the leading frames that hold the skeleton's calibration
            pose, not its motion (:meth:`primocap.data.bvh.Bvh.calibration_frames`; a warning
            says so): the motion starts with the next frame, at time 0.
    Returns:
        A :class:`Motion` on ``body`` at the BVH frame times, with ``meta["retarget"]`` a
        :class:`RetargetReport`.
    """
    calibration = bvh.calibration_frames() if drop_calibration else 0
    if calibration:
        warnings.warn(
            f"{bvh.path}: left out the first {calibration} frame(s), the skeleton's calibration pose "
            "(rotations 0) far from the motion's first pose",
            stacklevel=3,
        )
        bvh = bvh.without_first(calibration)
    names = list(bvh.names)
    mapping, map_name, log = resolve_map(names, bvh.parents, bvh.offsets, joint_map, body.semantic)
    label_src = {lab: names.index(src) for src, lab in mapping.items()}
    Gs_np, Ps_np = bvh.forward_kinematics()
    Gs = torch.as_tensor(Gs_np, dtype=torch.float64)
    Ps = torch.as_tensor(Ps_np, dtype=torch.float64)
    F = Gs.shape[0]

    # -- units, leg length, up axis --------------------------------------------------------
    def src_leg(side):
        a, b, c = (label_src[f"{side}_{p}"] for p in ("thigh", "shin", "foot"))
        return float(np.linalg.norm(Ps_np[0, b] - Ps_np[0, a]) + np.linalg.norm(Ps_np[0, c] - Ps_np[0, b]))

    leg_units = 0.5 * (src_leg("l") + src_leg("r"))
    if units == "auto":
        units = detect_units(leg_units)
    if units not in UNITS:
        raise PrimocapError(f"unknown unit {units!r}; choose from {', '.join(UNITS)}")
    scale = UNITS[units]
    if up == "auto":
        v = (Ps_np[:, label_src["head"]] - Ps_np[:, label_src["pelvis"]]).mean(0)
        up_vec, up_name = _snap_axis(v)
    else:
        if len(up) != 2 or up[0] not in "+-" or up[1].upper() not in "XYZ":
            raise PrimocapError(f"--up must be a signed axis such as +Y, got {up!r}")
        up_vec = np.zeros(3)
        up_vec["XYZ".index(up[1].upper())] = 1.0 if up[0] == "+" else -1.0
        up_name = up
    C = rotation_between(torch.as_tensor(up_vec), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    C = C.round()  # a signed permutation

    # -- target rest pose --------------------------------------------------------------------
    if shape is None:
        shape = body.shape_from_leg_length(leg_units * scale)
    shape = torch.as_tensor(shape, dtype=torch.float32).reshape(-1)
    with torch.no_grad():
        rest_t = body.rest_joints(shape[None])[0].double()
        leg_t = float(body.leg_length(shape[None])[0])
    tparents = body.parents
    tnames = body.joint_names
    Jt = len(tnames)
    passive = getattr(body, "passive_labels", frozenset())
    src_of = [-1 if body.semantic.get(n) in passive else label_src.get(body.semantic.get(n, ""), -1) for n in tnames]
    tchildren = [[] for _ in range(Jt)]
    for j, p in enumerate(tparents):
        if p >= 0:
            tchildren[p].append(j)

    def first_matched(j, roots):
        """First matched descendant of ``j`` per branch starting at ``roots``, at least 1 cm from ``j``."""
        out = []
        for c in roots:
            stack = [c]
            while stack:
                k = stack.pop(0)
                if src_of[k] >= 0 and (rest_t[k] - rest_t[j]).norm() > 0.01:
                    out.append(k)
                    break
                stack = tchildren[k] + stack
        return out

    def spread(V):
        """Median over frames of the second singular value of the unit source vectors V (F,k,3)
        relative to the first: near 0 when the vectors are collinear (no twist information)."""
        s = torch.linalg.svdvals(_unit(V))
        return float((s[:, 1] / s[:, 0].clamp_min(1e-9)).median())

    def source_vectors(j, ds):
        """(F, k, 3) source vectors from the joint matched to target ``j`` to those matched to ``ds``."""
        return torch.stack([SCs[:, src_of[d]] - SCs[:, src_of[j]] for d in ds], 1)

    def branch_targets(j):
        """-> (targets, spread): the first matched descendant per child branch, at least 1 cm
        away; where the source vectors to them are collinear (e.g. collars placed at the neck,
        as in CMU's boxing skeleton), one matched joint further down each branch, so that the
        Kabsch fit below gets the twist from the source instead of an arbitrary one (it was 173
        degrees off at the chest of ``Boxing_Toes.bvh``). ``spread``: whether the source vectors
        to the targets are not collinear (at least two of them)."""
        tg = first_matched(j, tchildren[j])
        if len(tg) < 2:
            return tg, False
        if spread(source_vectors(j, tg)) > 0.05:
            return tg, True
        deeper = [(first_matched(j, tchildren[d]) or [d])[0] for d in tg]
        if spread(source_vectors(j, deeper)) > 0.05:
            return deeper, True
        # collinear either way: the swing below follows the first vector, so keep one that has a length
        return (deeper if bool(source_vectors(j, tg)[:, 0].norm(dim=-1).median() < 1e-9) else tg), False

    tlab = {lab: tnames.index(n) for n, lab in body.semantic.items() if n in tnames}
    trunk = next((lab for lab in ("chest", "neck", "head") if lab in label_src and lab in tlab), None)
    hips_ok = all(lab in label_src and lab in tlab for lab in ("l_thigh", "r_thigh")) and trunk is not None

    def pelvis_frame(P, ix):
        """(..., 2, 3) orthonormal (lateral, up): hip sockets right -> left, and the trunk from
        their midpoint towards ``trunk``, orthogonalised."""
        lat = _unit(P[..., ix["l_thigh"], :] - P[..., ix["r_thigh"], :])
        up = P[..., ix[trunk], :] - 0.5 * (P[..., ix["l_thigh"], :] + P[..., ix["r_thigh"], :])
        up = _unit(up - (up * lat).sum(-1, keepdim=True) * lat)
        return torch.stack([lat, up], -2)

    SCs = (C @ Ps.unsqueeze(-1)).squeeze(-1)  # source positions in primocap axes (F,Js,3)
    A = C @ Gs @ C.T  # source world rotations in primocap axes (F,Js,3,3)
    eye = torch.eye(3, dtype=torch.float64).expand(F, 3, 3)
    G = [None] * Jt
    B = [None] * Jt
    for j in range(Jt):
        p = tparents[j]
        Gp = G[p] if p >= 0 else eye
        if src_of[j] < 0:
            G[j] = Gp
            continue
        tg, spread_ok = branch_targets(j)
        U = torch.stack([rest_t[d] - rest_t[j] for d in tg]) if tg else torch.zeros(0, 3, dtype=torch.float64)
        if len(tg):
            V = source_vectors(j, tg)
        if j == 0 and hips_ok:  # the pelvis: hip axis and trunk direction, whatever the skeleton's pelvis joints
            Gpos = _kabsch(pelvis_frame(rest_t, tlab), pelvis_frame(SCs, label_src), torch.ones(2, dtype=torch.float64))
        elif spread_ok and torch.linalg.matrix_rank(_unit(U), tol=0.05) >= 2:
            Gpos = _kabsch(_unit(U), _unit(V), torch.ones(len(tg), dtype=torch.float64))
        elif len(tg) >= 1:
            u = (Gp @ U[0]).reshape(F, 3)
            Gpos = rotation_between(u, V[:, 0]) @ Gp
        else:
            Gpos = Gp
        Aj = A[:, src_of[j]]
        B[j] = _procrustes((Aj.transpose(-1, -2) @ Gpos).sum(0))
        G[j] = Aj @ B[j]
    Gw = torch.stack(G, 1)  # (F, Jt, 3, 3)
    R = torch.empty_like(Gw)
    R[:, 0] = Gw[:, 0]
    for j in range(1, Jt):
        R[:, j] = Gw[:, tparents[j]].transpose(-1, -2) @ Gw[:, j]

    # -- translation and ground ------------------------------------------------------------
    s = leg_t / (leg_units * scale) * scale
    pelvis_t = s * SCs[:, label_src["pelvis"]]
    trans = pelvis_t - rest_t[0]
    motion = Motion(
        timestamps=bvh.timestamps,
        rotations=R.float().numpy(),
        trans=trans.float().numpy(),
        shape=shape.numpy(),
        body_id=body.body_id,
        joint_names=list(tnames),
        source=str(bvh.path),
        licence=licence,
    )
    if ground:
        motion.trans[:, 2] -= ground_offset(body, motion)
    height = leg_t * LEG_TO_HEIGHT
    motion.meta["retarget"] = RetargetReport(
        map_name=map_name,
        mapping=mapping,
        units=units,
        scale_to_m=scale,
        up_axis=up_name,
        source_leg_m=leg_units * scale,
        target_leg_m=leg_t,
        height_m=height,
        log=log,
        calibration_frames=calibration,
    )
    return motion


def ground_offset(body: BodyModel, motion: Motion, max_frames: int = 120, percentile: float = 2.0) -> float:
    """Height (m) of the body's lowest point over the clip (robust ``percentile`` of per-frame minima)."""
    idx = np.unique(np.linspace(0, motion.num_frames - 1, min(max_frames, motion.num_frames)).round().astype(int))
    R, tr, sh = motion.torch()
    with torch.no_grad():
        v = body(sh[None], R[idx], tr[idx]).vertices
    mins = v[..., 2].min(dim=1).values.double().numpy()
    return float(np.percentile(mins, percentile))


def source_and_target_joints(bvh, motion: Motion, body: BodyModel):
    """Joint positions of a retargeted clip on both sides: -> (source (F, Js, 3) in primocap's
    axes, target (F, Jt, 3) of the posed body, {semantic label: source joint index})."""
    rep: RetargetReport = motion.meta["retarget"]
    names = list(bvh.names)
    label_src = {lab: names.index(src) for src, lab in rep.mapping.items()}
    _, Ps = bvh.without_first(rep.calibration_frames).forward_kinematics()
    up_vec = np.zeros(3)
    up_vec["XYZ".index(rep.up_axis[1])] = 1.0 if rep.up_axis[0] == "+" else -1.0
    C = rotation_between(torch.as_tensor(up_vec), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).round().numpy()
    R, tr, sh = motion.torch()
    with torch.no_grad():
        J = body(sh[None], R, tr).joints.double().numpy()
    return Ps @ C.T, J, label_src


def bone_direction_agreement(bvh, motion: Motion, body: BodyModel) -> dict[str, float]:
    """Mean cosine, over the clip, between source and target world bone directions.

    For every matched target joint j and its first matched descendant d, compares the
    direction j->d of the posed target body with the direction of the matched source joints.
    Returns {target joint name: mean cosine}.
    """
    P, J, label_src = source_and_target_joints(bvh, motion, body)
    sh = torch.as_tensor(motion.shape, dtype=torch.float32)
    rest = body.rest_joints(sh[None])[0].detach().double().numpy()
    tnames = body.joint_names
    passive = getattr(body, "passive_labels", frozenset())
    src_of = [-1 if body.semantic.get(n) in passive else label_src.get(body.semantic.get(n, ""), -1) for n in tnames]
    out = {}
    for j, n in enumerate(tnames):
        if src_of[j] < 0:
            continue
        for d in range(j + 1, len(tnames)):
            if src_of[d] < 0 or np.linalg.norm(rest[d] - rest[j]) < 0.01:
                continue
            k, anc = d, False
            while k >= 0:
                k = body.parents[k]
                if k == j:
                    anc = True
                    break
                if k >= 0 and src_of[k] >= 0 and k != j:
                    break
            if not anc:
                continue
            a = J[:, d] - J[:, j]
            b = P[:, src_of[d]] - P[:, src_of[j]]
            na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
            ok = nb > 1e-6
            if ok.any():
                out[f"{n}->{tnames[d]}"] = float(np.mean((a * b).sum(-1)[ok] / (na[ok] * nb[ok])))
    return out

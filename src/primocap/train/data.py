"""Training windows drawn from a :class:`primocap.data.prepare.MotionCache`.

Each sample is a random window of 3-5 s (configurable) of one clip, ``n`` frames drawn at
random (sorted, irregular timestamps), optionally played faster or slower (``speed``), with
optional left/right mirroring, optionally played backwards (``reverse``), a random yaw, horizontal centring, translation and time
normalisation, and (``Normalisation.canonical_heading``) its heading turned to zero; with
``bounce``, its root height's variation about the window's mean scaled. With
``mix_upper``, some windows take their upper body's joint rotations from another window of the
batch (sampled at the same normalised times), so that joint-angle combinations the clips never
show together appear in training; with ``mix_limbs``, some windows take each limb
(:func:`limb_parts`) with even odds from its own other window. With ``balance``, clips of rare content (groups of
:func:`clip_group`) are drawn more often than their share of the frames. With ``jitter_deg``, each
window's joints (all but the root) are turned by a constant random rotation, a change of style
(posture, carriage) the clips do not show.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from primocap.data.motion import nearest_times
from primocap.geometry.rotations import (
    axis_angle_to_rotmat,
    mirror_x,
    rotation_z,
    rotmat_to_6d,
    sixd_to_rotmat,
    slerp_rotmat,
)
from primocap.model.config import Normalisation


@dataclass
class Batch:
    """A training batch. Shapes: B windows, n frames, J modelled joints, Ja all joints."""

    pose6d: torch.Tensor  # (B, n, J, 6)
    trans: torch.Tensor  # (B, n, 3) normalised
    t: torch.Tensor  # (B, n) in [0, 1]
    beta: torch.Tensor  # (B, S)
    center: torch.Tensor  # (B, 3) subtracted before scaling (metres)
    duration: torch.Tensor  # (B,) seconds of the window as presented
    heading: torch.Tensor  # (B,) turn about +z removed (radians): world = R_z(heading) (trans * scale) + center


def upper_body_joints(joint_names: list[str], parents: list[int]) -> list[int]:
    """Indices of the first joint whose name contains "spine" (case-insensitive) and of all its
    descendants (joints are ordered parents first): the trunk above the lower back, the neck, the
    head and the arms.

    Raises:
        PrimocapError: no joint name contains "spine".
    """
    first = next((i for i, n in enumerate(joint_names) if "spine" in n.lower()), None)
    if first is None:
        from primocap.errors import PrimocapError

        raise PrimocapError(f"no joint named like 'spine' among {joint_names}: cannot tell the upper body")
    return descendants(parents, [first])


MotionAugmentation = Literal["speed", "bounce", "jitter_deg", "mix_upper", "mix_limbs", "reverse"]
"""The options of ``train prior`` that vary the training motions themselves (beyond the
still and T-pose windows, which each training command sets on its own)."""


def motion_augmentations(options: dict, body) -> dict:
    """:class:`WindowSampler` keyword arguments for the motion augmentations of a training
    command's ``options`` (``train prior``'s fields by name: :data:`MotionAugmentation`; those
    missing are off), on ``body``'s skeleton."""
    kw = {
        "speed": tuple(options.get("speed", (1.0, 1.0))),
        "bounce": tuple(options.get("bounce", (1.0, 1.0))),
        "jitter_deg": float(options.get("jitter_deg", 0.0)),
        "mix_upper": float(options.get("mix_upper", 0.0)),
        "mix_limbs": float(options.get("mix_limbs", 0.0)),
        "reverse": float(options.get("reverse", 0.0)),
        "parents": body.parents,
    }
    kw["upper"] = upper_body_joints(body.joint_names, body.parents) if kw["mix_upper"] > 0 else None
    return kw


def descendants(parents: list[int], roots) -> list[int]:
    """Sorted indices of ``roots`` and all their descendants (joints are ordered parents first)."""
    out = set(roots)
    for i, p in enumerate(parents):
        if p in out:
            out.add(i)
    return sorted(out)


def limb_parts(parents: list[int]) -> list[list[int]]:
    """The body split into a trunk and its limbs, from the tree alone: a limb is the subtree of a
    child of a joint with three or more children (the pelvis: two legs and the spine; the chest:
    two arms and the neck) that has no such joint inside it. Returns ``[trunk, limb, ...]``, each
    a sorted list of joint indices (joints are ordered parents first); the trunk holds the root
    and every joint in no limb.
    """
    children: list[list[int]] = [[] for _ in parents]
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)
    hubs = {j for j, c in enumerate(children) if len(c) >= 3}
    subtrees = [descendants(parents, [c]) for j in sorted(hubs) for c in children[j]]
    limbs = [t for t in subtrees if not hubs & set(t)]
    inside = {j for limb in limbs for j in limb}
    return [[j for j in range(len(parents)) if j not in inside], *limbs]


def clip_group(clip: dict) -> str:
    """The group a clip is balanced in: ``DATASET_CONTENT`` for names of the form
    ``DATASET_CONTENT_STYLE_NNN`` (Bandai Namco's), else the folder of its ``source``."""
    stem = clip["name"].rsplit(".", 1)[0]
    parts = stem.split("_")
    if len(parts) >= 4:
        return "_".join(parts[:2])
    return clip.get("source", clip["name"]).replace("\\", "/").rpartition("/")[0]


def clip_weights(clips: list[dict], balance: float = 0.0) -> np.ndarray:
    """Probability of drawing each clip: its frames times its group's frames to the power
    ``-balance``, so that each group (:func:`clip_group`) is drawn in proportion to its frames
    to the power ``1 - balance`` (0: every frame equally likely; 1: every group equally often)."""
    frames = np.array([c["frames"] for c in clips], dtype=np.float64)
    groups = [clip_group(c) for c in clips]
    total: dict[str, float] = {}
    for g, f in zip(groups, frames):
        total[g] = total.get(g, 0.0) + f
    w = frames * np.array([total[g] for g in groups]) ** -balance
    return w / w.sum()


def mirror_permutation(joint_names: list[str]) -> list[int]:
    """Index of each joint's left/right twin (itself for central joints)."""
    out = []
    for n in joint_names:
        twin = n
        for a, b in (
            ("Left", "Right"),
            ("Right", "Left"),
            ("LHip", "RHip"),
            ("RHip", "LHip"),
            ("LThumb", "RThumb"),
            ("RThumb", "LThumb"),
        ):
            if n.startswith(a):
                twin = b + n[len(a) :]
                break
        out.append(joint_names.index(twin) if twin in joint_names else joint_names.index(n))
    return out


class WindowSampler:
    """Random windows from the clips of one split, reproducible from (seed, step)."""

    def __init__(
        self,
        cache,
        split: str,
        modelled: list[int],
        norm: Normalisation,
        mirror: bool = True,
        seed: int = 0,
        speed: tuple[float, float] = (1.0, 1.0),
        still: float = 0.0,
        mix_upper: float = 0.0,
        upper: list[int] | None = None,
        jitter_deg: float = 0.0,
        balance: float = 0.0,
        mix_limbs: float = 0.0,
        parents: list[int] | None = None,
        reverse: float = 0.0,
        tpose: float = 0.0,
        tpose_rotations: torch.Tensor | None = None,
        bounce: tuple[float, float] = (1.0, 1.0),
    ):
        self.cache = cache
        self.clips = [c for c in cache.clip_indices(split) if cache.clips[c]["frames"] >= 8]
        if not self.clips:
            from primocap.errors import PrimocapError

            raise PrimocapError(f"the cache has no clips in split {split!r}", cache.root)
        self.modelled = torch.as_tensor(modelled)
        self.norm = norm
        self.mirror = mirror
        self.seed = seed
        self.speed = speed
        """(lo, hi): each window plays its clip at a speed drawn log-uniformly in [lo, hi]."""
        self.bounce = bounce
        """(lo, hi): each window's root height moves about its mean by a factor drawn
        log-uniformly in [lo, hi] (a bouncier or flatter gait, a deeper or shallower crouch)."""
        self.still = still
        """Probability that a window holds its first frame still over its timestamps (a person standing still)."""
        self.reverse = reverse
        """Probability that a window plays its stretch of clip backwards in time (the same poses,
        the last first: walking backwards, sitting down from standing up)."""
        self.tpose = tpose
        """Probability that a window opens standing in a T-pose, as mocap takes start: until a
        time drawn uniformly over 1.2 times the window's length (about one window in six stays so
        throughout) the body holds that time's frame with its arms as in ``tpose_rotations``
        ((J, 3, 3) over all the body's joints: :meth:`~primocap.body.base.BodyModel.t_pose`), then
        the motion goes on and the arms turn into its own over 0.3-1 s."""
        if tpose > 0:
            if tpose_rotations is None:
                from primocap.errors import PrimocapError

                raise PrimocapError("tpose needs the T-pose's rotations (tpose_rotations=...)")
            rest = torch.eye(3).expand_as(tpose_rotations)
            posed = (tpose_rotations - rest).abs().flatten(1).amax(1) > 1e-6
            self.tpose_mod = torch.as_tensor([i for i, j in enumerate(modelled) if bool(posed[j])])
            self.tpose_R = tpose_rotations[torch.as_tensor(modelled)][self.tpose_mod].float()
        self.mix_upper = mix_upper
        """Probability that a window takes its upper body (``upper``) from another window of the batch."""
        if mix_upper > 0:
            if upper is None:
                from primocap.errors import PrimocapError

                raise PrimocapError("mix_upper needs the upper body's joints (upper=...)")
            mod = list(modelled)
            self.upper_mod = torch.as_tensor([mod.index(j) for j in upper if j in mod])
        self.mix_limbs = mix_limbs
        """Probability that a window takes each of its limbs, with even odds, from its own other
        window of the batch (limbs of the tree ``parents``: :func:`limb_parts`)."""
        if mix_limbs > 0:
            if parents is None:
                from primocap.errors import PrimocapError

                raise PrimocapError("mix_limbs needs the skeleton's tree (parents=...)")
            mod = list(modelled)
            limbs = [[mod.index(j) for j in p if j in mod] for p in limb_parts(parents)[1:]]
            self.limbs_mod = [torch.as_tensor(p) for p in limbs if p]
        self.jitter = float(np.deg2rad(jitter_deg))
        """Joint-offset scale (radians): each window draws s uniformly in [0, jitter], then for every
        non-root joint an axis-angle offset with components N(0, s^2), applied (in the joint's frame) to
        all its frames."""
        self.p = clip_weights([cache.clips[c] for c in self.clips], balance)
        """Probability of each clip (:func:`clip_weights`)."""
        names = cache.meta["joint_names"]
        perm = mirror_permutation(names)
        self.mirror_perm = torch.as_tensor(perm)[self.modelled]
        # map full joint indices of the mirrored twins back into the modelled subset
        mod = list(modelled)
        self.mirror_mod = torch.as_tensor([mod.index(perm[j]) if perm[j] in mod else i for i, j in enumerate(mod)])

    def batch(self, step: int, batch_size: int) -> Batch:
        rng = np.random.default_rng([self.seed, step])
        out = [self.window(rng) for _ in range(batch_size)]
        return self.mix(Batch(*(torch.stack(x) for x in zip(*out))), step)

    def mix(self, b: Batch, step: int) -> Batch:
        """The batch-level augmentations of step ``step``, in place on the windows ``b``: upper
        bodies and limbs taken from other windows, joint offsets. -> ``b``."""
        B = b.t.shape[0]
        if self.mix_upper > 0 and B > 1:
            self._mix_upper(b, np.random.default_rng([self.seed, step, 1]))
        if self.mix_limbs > 0 and B > 1:
            self._mix_limbs(b, np.random.default_rng([self.seed, step, 3]))
        if self.jitter > 0:
            self._jitter(b, np.random.default_rng([self.seed, step, 2]))
        return b

    def _jitter(self, b: Batch, rng) -> None:
        """In place: every joint but the root of each window turned by its own constant offset."""
        B, _, J, _ = b.pose6d.shape
        s = rng.uniform(0.0, self.jitter, size=(B, 1, 1))
        off = axis_angle_to_rotmat(torch.from_numpy((rng.standard_normal((B, J - 1, 3)) * s).astype(np.float32)))
        b.pose6d[:, :, 1:] = rotmat_to_6d(sixd_to_rotmat(b.pose6d[:, :, 1:]) @ off[:, None])

    def _mix_upper(self, b: Batch, rng) -> None:
        """In place: each chosen window's upper-body rotations become those of another window
        (a random derangement of the batch), taken at the nearest frame in normalised time."""
        B = b.t.shape[0]
        donor = (np.arange(B) + rng.integers(1, B, size=B)) % B
        chosen = np.nonzero(rng.random(B) < self.mix_upper)[0]
        src = b.pose6d.clone()
        for i in chosen:
            d = int(donor[i])
            j = torch.from_numpy(nearest_times(b.t[d].numpy(), b.t[i].numpy()))
            b.pose6d[i][:, self.upper_mod] = src[d][j][:, self.upper_mod]

    def _mix_limbs(self, b: Batch, rng) -> None:
        """In place: each limb of each chosen window, with even odds, becomes that of another
        window drawn for it alone, taken at the nearest frame in normalised time."""
        B = b.t.shape[0]
        src = b.pose6d.clone()
        for i in np.nonzero(rng.random(B) < self.mix_limbs)[0]:
            for limb in self.limbs_mod:
                if rng.random() < 0.5:
                    d = int((i + rng.integers(1, B)) % B)
                    j = torch.from_numpy(nearest_times(b.t[d].numpy(), b.t[i].numpy()))
                    b.pose6d[i][:, limb] = src[d][j][:, limb]

    def _open_in_tpose(self, R: torch.Tensor, t: torch.Tensor, start: float, span: float) -> None:
        """In place: the arms of the window's rotations R (n, J, 3, 3), at normalised times t (n,),
        in the T-pose until ``start``, then turning (slerp) into the motion's over ``span``."""
        w = ((t - start) / span).clamp(0.0, 1.0)  # 0: T-pose, 1: the motion
        T = self.tpose_R.expand(len(t), -1, -1, -1)
        R[:, self.tpose_mod] = slerp_rotmat(T, R[:, self.tpose_mod], w[:, None].expand(-1, len(self.tpose_mod)))

    def window(self, rng, duration: float | None = None, clip: int | None = None, frames: int | None = None):
        norm = self.norm
        c = self.clips[rng.choice(len(self.clips), p=self.p)] if clip is None else clip
        a, b = int(self.cache.offsets[c]), int(self.cache.offsets[c + 1])
        times = np.asarray(self.cache.times[a:b], dtype=np.float64)
        dur = rng.uniform(norm.window_min_s, norm.window_max_s) if duration is None else duration
        speed = 1.0 if self.speed[0] == self.speed[1] == 1.0 else float(np.exp(rng.uniform(*np.log(self.speed))))
        dur = min(dur * speed, times[-1] - times[0])  # seconds of the clip shown in the window
        start_max = times[-1] - dur
        t0 = rng.uniform(times[0], start_max) if start_max > times[0] else times[0]
        idx = np.nonzero((times >= t0) & (times <= t0 + dur + 1e-6))[0]
        n = norm.frames if frames is None else frames
        pick = np.sort(rng.choice(idx, size=n, replace=len(idx) < n)) if len(idx) != n else idx
        shown = np.full_like(pick, pick[0]) if self.still > 0 and rng.random() < self.still else pick
        at = times[pick] - times[idx[0]]  # seconds into the window
        if self.reverse > 0 and rng.random() < self.reverse:  # frame k shows frame n - 1 - k at its mirrored time
            shown, at = shown[::-1].copy(), times[idx[-1]] - times[pick[::-1]]
        t = torch.from_numpy((at / max(dur, 1e-6)).astype(np.float32))
        opening = None  # (start, span) in normalised time of a T-pose opening
        if self.tpose > 0 and rng.random() < self.tpose:
            opening = (rng.uniform(0.0, 1.2), rng.uniform(0.3, 1.0) / max(float(dur / speed), 1e-6))
            moving = np.nonzero(t.numpy() >= opening[0])[0]
            first = moving[0] if len(moving) else len(shown) - 1  # the frame held until then
            shown = shown.copy()
            shown[:first] = shown[first]
        r6 = torch.from_numpy(np.asarray(self.cache.rot6d[a + shown], dtype=np.float32))[:, self.modelled]  # (n, J, 6)
        tr = torch.from_numpy(np.asarray(self.cache.trans[a + shown], dtype=np.float32))
        beta = torch.from_numpy(np.array(self.cache.shapes[c], dtype=np.float32))
        if self.bounce[0] != 1.0 or self.bounce[1] != 1.0:
            z = tr[:, 2]
            s = float(np.exp(rng.uniform(*np.log(self.bounce))))
            tr = torch.cat([tr[:, :2], (z.mean() + s * (z - z.mean()))[:, None]], dim=1)
        R = sixd_to_rotmat(r6)
        if opening is not None:
            self._open_in_tpose(R, t, *opening)
        if self.mirror and rng.random() < 0.5:
            R = mirror_x(R)[:, self.mirror_mod]
            tr = tr * torch.tensor([-1.0, 1.0, 1.0])
        Ry = rotation_z(torch.tensor(rng.uniform(-np.pi, np.pi), dtype=torch.float32))
        R[:, 0], trn, center, h = norm.window(Ry @ R[:, 0], tr @ Ry.T)
        return rotmat_to_6d(R), trn, t, beta, center, torch.tensor(float(dur / speed)), h

"""Markerless capture from an untracked point-cloud sequence (paper section 4.5).

Per window of the input (sequences longer than ``window_s`` are cut into overlapping windows
whose results are cross-faded, so the cost is linear in the length):

1. normalise time to [0, 1] and centre the clouds horizontally;
2. initialise the latent primitives z from the point-cloud encoder (posterior mean) and the
   shape beta = 0 (the mean body); the decoded path's horizontal drift is read from the points
   (``read_drift``), and its height (``read_height``);
3. optimise z, beta and a small global offset (and drift) with Adam to minimise the Chamfer distance
   (:mod:`primocap.geometry.chamfer`) between the decoded decimated meshes (area-uniform
   surface samples) at the input timestamps and the input clouds (eq. 6);
4. decode at any output timestamps.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import json
import math
import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from primocap.body.metrics import full_rotations
from primocap.capture.settings import CaptureSettings
from primocap.errors import PrimocapError
from primocap.geometry.chamfer import PointTrees, chamfer_distance, nearest_pairs
from primocap.geometry.rotations import (
    axis_angle_to_rotmat,
    mirror_x,
    rotation_z,
    rotmat_to_6d,
    rotmat_to_axis_angle,
    sixd_to_rotmat,
)
from primocap.geometry.sampling import interpolate_barycentric, sample_surface_barycentric, sample_surface_padded
from primocap.geometry.scene import Plane
from primocap.io.pointclouds import PointCloudSequence
from primocap.model.config import Normalisation
from primocap.model.pointnet import cloud_centre
from primocap.runtime import side_by_side


@dataclass
class CaptureResult:
    timestamps: np.ndarray  # (T,) output seconds
    rotations: np.ndarray  # (T, J, 3, 3)
    trans: np.ndarray  # (T, 3)
    shape: np.ndarray  # (S,)
    latents: np.ndarray  # (W, m, D)
    window_starts: np.ndarray  # (W,) seconds
    window_ends: np.ndarray
    chamfer_mm_init: float
    chamfer_mm: float
    seconds: float
    frames_in: int
    history: list = field(default_factory=list)
    orientation_margin: np.ndarray | None = None
    """(W,) per window: (best facing the other way - kept) / kept, the mean Chamfer over the last
    front/back probe steps of the starting hypotheses, or the fitted Chamfers where the
    confirmation (``flip_confirm_margin``) compared them (NaN where the probe did not run)."""

    patches: np.ndarray | None = None
    """(P, 3) the stretches fitted again and kept (``patch_ratio``): where each patch is blended in
    (start, end seconds) and the fraction by which it lowered the fitted Chamfer of its frames."""

    @property
    def orientation_margin_min(self) -> float | None:
        """The smallest margin over the windows (None where no window has one)."""
        m = self.orientation_margin
        return None if m is None or not np.isfinite(m).any() else float(np.nanmin(m))


def in_input_frame(res: CaptureResult, body, Q: np.ndarray) -> CaptureResult:
    """The result of a capture run on points turned by ``Q`` (input -> Z up), turned back into
    the input's frame: every vertex v becomes Q^T v (root rotation and translation change)."""
    from dataclasses import replace

    Q = np.asarray(Q, np.float64)
    if np.allclose(Q, np.eye(3)):
        return res
    with torch.no_grad():
        rest0 = body.rest_joints(torch.as_tensor(res.shape, dtype=torch.float32)[None])[0, 0].double().numpy()
    R = res.rotations.astype(np.float64).copy()
    R[:, 0] = Q.T @ R[:, 0]
    trans = (res.trans.astype(np.float64) + rest0) @ Q - rest0  # Q^T (rest0 + T) - rest0, row vectors
    return replace(res, rotations=R.astype(res.rotations.dtype), trans=trans.astype(res.trans.dtype))


def plan_windows(t: np.ndarray, window_s: float, overlap_s: float) -> list[tuple[float, float]]:
    """Windows [a, b] covering [t0, t_end] with the given overlap; one window if it fits."""
    t0, t1 = float(t[0]), float(t[-1])
    if t1 - t0 <= window_s * 1.25:
        return [(t0, t1)]
    if overlap_s >= window_s:
        raise PrimocapError("--overlap must be shorter than the window")
    step = window_s - overlap_s
    k = math.ceil((t1 - t0 - window_s) / step) + 1
    step = (t1 - t0 - window_s) / (k - 1)
    return [(t0 + i * step, t0 + i * step + window_s) for i in range(k)]


@functools.cache
def _libc_malloc_trim():
    """glibc's ``malloc_trim`` (None elsewhere: macOS, Windows, musl)."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def return_freed_memory() -> None:
    """Hand memory freed by the last window back to the OS. Without this, glibc keeps the freed
    arenas of each window's tensors fragmented, and resident memory grew ~5 MB per window
    (``benchmarks/bench_memory.py --no-trim``); with it, resident memory stays flat over a long input."""
    trim = _libc_malloc_trim()
    if trim is not None:
        trim(0)


def _subsample(points: list[np.ndarray], k: int, rng) -> list[np.ndarray]:
    return [p if len(p) <= k else p[rng.choice(len(p), k, replace=False)] for p in points]


def reads_heading(encoder) -> bool:
    """Whether ``encoder`` (or None) reads the heading and root centre (:class:`primocap.model.pointnet.PointEncoderConfig`)."""
    return encoder is not None and encoder.pcfg.heading


def start_count(encoder, s: CaptureSettings) -> int:
    """How many starting hypotheses :class:`WindowFit` tries with the front/back probe."""
    if not reads_heading(encoder):
        return 2
    return s.heading_readings + (1 if s.flip_first_reading else 0)


def facing_spacing(encoder, s: CaptureSettings) -> float:
    """The angle (radians) between the facings of neighbouring starting readings: pi for the
    front/back pair, pi / 2 with quarter turns. Two fits whose facings differ by more than half
    of it are rivals for the front/back probe and its confirmation."""
    return 2 * math.pi / (s.heading_readings if reads_heading(encoder) else 2)


class WindowFit:
    """Latent fit of one window (holds its variables; the models stay stateless)."""

    def __init__(
        self,
        prior,
        encoder,
        body,
        norm: Normalisation,
        seq: PointCloudSequence,
        idx,
        t_a,
        t_b,
        s: CaptureSettings,
        floor: Plane | None = None,
    ):
        self.prior, self.body, self.norm, self.s, self.floor = prior, body, norm, s, floor
        rng = np.random.default_rng([s.seed, int(t_a * 1000)])
        self.t_a, self.dur = t_a, max(t_b - t_a, 1e-3)
        self.t_in = torch.as_tensor((seq.timestamps[idx] - t_a) / self.dur, dtype=torch.float32)
        pts = [seq.points[i] for i in idx]
        enc_pts = _subsample(pts, s.encoder_points, rng)
        P = max(len(p) for p in enc_pts)
        n = len(idx)
        buf = torch.zeros(1, n, P, 3)
        mask = torch.zeros(1, n, P, dtype=torch.bool)
        for i, p in enumerate(enc_pts):
            buf[0, i, : len(p)] = torch.as_tensor(p)
            mask[0, i, : len(p)] = True
        self.center = cloud_centre(buf, mask)[0]  # as in training: the encoder reads clouds relative to it
        buf = torch.where(mask[..., None], (buf - self.center) / norm.trans_scale, 0.0)
        # the starting hypotheses (z0, yaw, offset, flip), each a front/back reading of the window
        if reads_heading(encoder):  # the encoder reads heading and centre
            with torch.no_grad():
                h, mu, _, c = encoder.hypotheses(
                    buf,
                    mask,
                    self.t_in[None],
                    gen=torch.Generator().manual_seed(s.seed),
                    readings=s.heading_readings,
                    turns=s.heading_turns,
                )
            self.starts = [(mu[0, k], float(h[0, k]), c[0, k] * norm.trans_scale, 0.0) for k in range(2)]
            if s.flip_first_reading:  # the first reading's motion with the body turned round (walking backwards)
                self.starts.append((mu[0, 0], float(h[0, 0]), c[0, 0] * norm.trans_scale, math.pi))
            self.starts += [(mu[0, k], float(h[0, k]), c[0, k] * norm.trans_scale, 0.0) for k in range(2, h.shape[1])]
        else:  # the decoded body and it turned by pi; z = 0 (the prior's mean) without an encoder
            if encoder is None:
                z = torch.zeros(prior.cfg.num_primitives, prior.cfg.latent_dim)
            else:
                with torch.no_grad():
                    z = encoder(buf, mask, self.t_in[None])[0][0]
            self.starts = [(z, 0.0, torch.zeros(3), flip) for flip in (0.0, math.pi)]
        self.rival_cos = math.cos(0.5 * facing_spacing(encoder, s))  # facings further apart are rivals
        self.z = torch.zeros(prior.cfg.num_primitives, prior.cfg.latent_dim, requires_grad=True)
        self.beta = torch.zeros(body.shape_dim, requires_grad=True)
        self.is_patch = False  # a window fitted again over another's poor stretch (plan_patch)
        self.t_mid = float(self.t_in.mean())
        self.offset = torch.zeros(2, 3, requires_grad=True)  # the path's shift and its drift over the window (m)
        self.yaw = torch.zeros(1, requires_grad=True)  # global turn about the vertical through the centre
        self.flip = 0.0  # fixed turn (radians) of the body about its own vertical axis (root joint)
        self.start(0)
        # residual on knots (used by the refinement stage only)
        dt = float(np.median(np.diff(seq.timestamps[idx]))) if n > 1 else self.dur
        k = max(2, int(math.ceil(self.dur / max(s.knot_s, dt, 1e-3) - 1e-6)) + 1)
        self.dpose = torch.zeros(k, len(body.modelled_indices), 3, requires_grad=True)
        self.dtrans = torch.zeros(k, 3, requires_grad=True)
        self.use_residual = False
        self.orientation_margin = float("nan")
        self.rivals: list[tuple[int, _Tried, float]] = []  # the probe's runners-up, best first (start, fit, margin)
        fit_pts = [torch.as_tensor(p) for p in _subsample(pts, s.fit_points, rng)]
        self.fit_pad = torch.nn.utils.rnn.pad_sequence(fit_pts, batch_first=True)  # (n, N, 3), zero-padded
        self.fit_len = [len(p) for p in fit_pts]
        self.fit_trees = PointTrees(self.fit_pad, self.fit_len)  # the points stay: their trees are built once
        self.samples = s.surface_samples  # surface samples per frame of the fitted Chamfer
        self.all_pts = [torch.as_tensor(p) for p in _subsample(pts, s.report_points, rng)]
        # the probes' subset: probe_points of each frame's fitted points, and samples in proportion
        if s.probe_points:
            probe = [p[rng.permutation(len(p))[: s.probe_points]] for p in fit_pts]
            probe_pad, probe_len = torch.nn.utils.rnn.pad_sequence(probe, batch_first=True), [len(p) for p in probe]
            self.probe = (probe_pad, probe_len, PointTrees(probe_pad, probe_len))
        else:
            self.probe = (self.fit_pad, self.fit_len, self.fit_trees)
        self.probe_samples = max(1, round(s.surface_samples * max(self.probe[1]) / max(self.fit_len)))

    @property
    def shape_fixed(self) -> bool:
        """Whether the body shape stays as set: a patch keeps the shape of the window it patches
        (the capture decodes one body)."""
        return self.is_patch

    @contextlib.contextmanager
    def on_points(self, pad, lengths, trees, samples: int):
        """Within: the fitted Chamfer against other points (padded, their lengths and
        :class:`PointTrees`, one frame per input time fitted) with ``samples`` surface samples."""
        full = (self.fit_pad, self.fit_len, self.fit_trees, self.samples)
        self.fit_pad, self.fit_len, self.fit_trees, self.samples = pad, lengths, trees, samples
        try:
            yield
        finally:
            self.fit_pad, self.fit_len, self.fit_trees, self.samples = full

    def coarse(self):
        """Within: the fitted Chamfer on the probes' subset of points and samples (``probe_points``)."""
        return self.on_points(*self.probe, self.probe_samples)

    @torch.no_grad()
    def start(self, k: int) -> None:
        """Set (z, yaw, offset, flip) to starting hypothesis ``k`` (z0 follows, for the regulariser)."""
        z0, yaw, offset, self.flip = self.starts[k]
        self.z0 = z0.detach().clone()
        self.z.copy_(z0)
        self.yaw.fill_(yaw)
        self.offset.zero_()
        self.offset[0].copy_(offset)

    def release(self) -> None:
        """Drop the window's points and the probe's runner-up (the fitted variables stay, for decoding)."""
        self.fit_pad, self.fit_len, self.fit_trees, self.probe, self.all_pts = None, None, None, None, []
        self.rivals = []

    def decode(self, t_norm: torch.Tensor, beta: torch.Tensor | None = None):
        """Rotations (T, J, 3, 3) of all joints and translations (T, 3) metres at normalised times."""
        beta = self.beta if beta is None else beta
        dec = self.prior.decoder(self.z[None], beta[None], t_norm[None])
        p6 = dec.pose6d[0]
        if self.use_residual:
            p6 = rotmat_to_6d(sixd_to_rotmat(p6) @ axis_angle_to_rotmat(knot_interp(self.dpose, t_norm)))
        R = full_rotations(p6, self.body.modelled_indices, self.body.num_joints)
        Ry = rotation_z(self.yaw[0])
        R = torch.cat(
            [(rotation_z(self.yaw[0] + self.flip) @ R[:, 0])[:, None], R[:, 1:]], dim=1
        )  # the flip turns the body only
        T = (dec.trans[0] * self.norm.trans_scale) @ Ry.T + self.center + self.offset[0]
        T = T + (t_norm - self.t_mid)[:, None] * self.offset[1]
        if self.use_residual:
            T = T + 0.1 * knot_interp(self.dtrans, t_norm)
        return R, T

    def surface(self, body, t_norm, gen, samples):
        R, T = self.decode(t_norm)
        V = body(self.beta[None], R, T).vertices
        return sample_surface_padded(V, body.faces(), samples, gen)

    def chamfer_per_frame(self, gen, reduction: str = "none", t_norm: torch.Tensor | None = None) -> torch.Tensor:
        """The fitted (weighted, optionally robust) Chamfer of each input frame (n,), metres;
        ``t_norm``: the frames' normalised times, where the points fitted are another window's."""
        t = self.t_in if t_norm is None else t_norm
        return self._chamfer(self.surface(self.body, t, gen, self.samples), reduction)

    def below_floor(self, S: torch.Tensor) -> torch.Tensor:
        """Mean depth (metres) of the surface samples S (n, K, 3) below the floor (0 without one)."""
        if self.floor is None:
            return S.new_zeros(())
        normal = torch.as_tensor(self.floor.normal, dtype=S.dtype)
        return torch.relu(self.floor.offset - S @ normal).mean()

    def _pairs(self, S: torch.Tensor):
        """Nearest-neighbour pairs of the fitted Chamfer: each point's nearest surface sample, and
        each of the first ``reverse_samples`` samples' nearest point."""
        k, w = self.s.reverse_samples or S.shape[1], torch.get_num_threads()
        return (
            nearest_pairs(self.fit_pad, S, lengths=self.fit_len, directions="points_to_surface", workers=w)[0],
            self.fit_trees.nearest(S[:, :k], workers=w),
        )

    def _chamfer(self, S: torch.Tensor, reduction: str, pairs=None) -> torch.Tensor:
        """The fitted Chamfer: ``points_weight`` x points-to-body + the rest x body-to-points (on
        the first ``reverse_samples`` samples), robust where asked; ``pairs`` from :meth:`_pairs`."""
        robust = {"trim": {"kind": "trim", "keep": 0.9}, "huber": {"kind": "huber", "delta": 0.02}}.get(self.s.robust)
        pairs = self._pairs(S) if pairs is None else pairs
        k, w = self.s.reverse_samples or S.shape[1], self.s.points_weight
        common = {"lengths": self.fit_len, "robust": robust, "reduction": reduction}
        to_body = chamfer_distance(self.fit_pad, S, directions="points_to_surface", pairs=(pairs[0], None), **common)
        to_pts = chamfer_distance(
            self.fit_pad, S[:, :k], directions="surface_to_points", pairs=(None, pairs[1]), **common
        )
        return w * to_body + (1 - w) * to_pts

    def loss(self, gen, match=None):
        """-> (fitted Chamfer, total loss, match). ``match`` (surface samples as face indices and
        barycentric weights, and their nearest-neighbour pairs with the points) is returned for
        the next steps to reuse (``match_every``); ``None``: fresh samples and pairs."""
        R, T = self.decode(self.t_in)
        V = self.body(self.beta[None], R, T).vertices
        faces = self.body.faces()
        if match is None:
            face_idx, bary = sample_surface_barycentric(V, faces, self.samples, gen)
            samples = (torch.stack(face_idx), torch.stack(bary))
            S = interpolate_barycentric(V, faces, *samples)
            match = (samples, self._pairs(S))
        else:
            S = interpolate_barycentric(V, faces, *match[0])
        cd = self._chamfer(S, reduction="mean", pairs=match[1])
        reg = self.s.latent_weight * (self.z - self.z0).pow(2).mean()
        if self.s.floor_weight > 0:
            reg = reg + self.s.floor_weight * self.below_floor(S)
        if self.use_residual:
            reg = reg + self.s.residual_weight * self.dpose.pow(2).mean()
            if len(self.dpose) > 2:
                d2 = self.dpose[2:] - 2 * self.dpose[1:-1] + self.dpose[:-2]
                t2 = self.dtrans[2:] - 2 * self.dtrans[1:-1] + self.dtrans[:-2]
                reg = reg + self.s.smooth_weight * (d2.pow(2).mean() + t2.pow(2).mean())
        return cd, cd + reg, match

    @torch.no_grad()
    def chamfer_mm(self, body_full, gen, patch: WindowFit | None = None, weight: np.ndarray | None = None) -> float:
        """The reported Chamfer (mm) of this window's fit to its points (``report_points``), or of
        it blended with a ``patch`` fit with ``weight`` (per frame of this window)."""
        if patch is None:
            S = self.surface(body_full, self.t_in, gen, self.s.report_points)
        else:
            t = self.t_a + self.dur * self.t_in.double().numpy()
            R, T = decode_blend([(self, 1 - weight), (patch, weight)], t, self.beta)
            V = body_full(self.beta[None], R, T).vertices
            S = sample_surface_padded(V, body_full.faces(), self.s.report_points, gen)
        return float(chamfer_distance(self.all_pts, S, workers=torch.get_num_threads())) * 1000

    @torch.no_grad()
    def median_gap(self) -> torch.Tensor:
        """(n, 3) metres: per frame, the points' median less the decoded body's (surface samples)."""
        S = self.surface(self.body, self.t_in, torch.Generator().manual_seed(self.s.seed), self.samples)
        pts = torch.stack([self.fit_pad[i, :m].median(dim=0).values for i, m in enumerate(self.fit_len)])
        return pts - S.median(dim=1).values

    @torch.no_grad()
    def read_drift(self) -> None:
        """Tilt the decoded path in time (the offset's drift, horizontal) so that the body's
        median follows the points' median over the window: the least-squares line through
        their differences per frame (:meth:`median_gap`)."""
        self.offset[1].zero_()
        w = self.t_in - self.t_mid
        if len(w) < 3 or float((w * w).sum()) <= 0:
            return
        d = self.median_gap()[:, :2]  # (n, 2)
        self.offset[1, :2] = (w[:, None] * (d - d.mean(0))).sum(0) / (w * w).sum()

    @torch.no_grad()
    def read_height(self) -> None:
        """Move the decoded body vertically by the mean over frames of :meth:`median_gap`'s height."""
        self.offset[0, 2] += self.median_gap()[:, 2].mean()

    @torch.no_grad()
    def read_shape(self, candidates: int) -> float | None:
        """Set the body's height (the body's :meth:`~primocap.body.base.BodyModel.height_shape`,
        the mean body otherwise): of ``candidates`` heights evenly spread over the model's range,
        each moved to the points' height (:meth:`read_height`, where it is on), the one with the lowest fitted
        Chamfer, refined by the vertex of the parabola through it and its two neighbours. The
        surface samples are drawn alike for each height. -> that Chamfer (metres), None where the
        body has no height control or the shape is fixed (a patch's)."""
        if self.shape_fixed or candidates < 3 or self.body.height_shape(0.5) is None:
            return None

        def cost(u: float) -> float:
            self.beta.copy_(self.body.height_shape(u))
            if self.s.read_height:
                self.read_height()
            return float(self.loss(torch.Generator().manual_seed(self.s.seed))[0])

        us = np.linspace(0.0, 1.0, candidates)
        cs = np.array([cost(u) for u in us])
        j = int(np.argmin(cs))
        best_u, best = float(us[j]), float(cs[j])
        if 0 < j < len(us) - 1:
            a, b, c = cs[j - 1], cs[j], cs[j + 1]  # equal spacing h: vertex at u_j + h (a - c) / (2 (a - 2b + c))
            if a - 2 * b + c > 0:
                u = float(us[j] + (us[1] - us[0]) * (a - c) / (2 * (a - 2 * b + c)))
                if (cu := cost(u)) < best:
                    best_u, best = u, cu
        cost(best_u)
        return best

    @torch.no_grad()
    def pick_heading(self, candidates: int, gen) -> float:
        """Start from the best by Chamfer of ``candidates`` global turns evenly spaced from the
        current one (guards against front/back flips and a heading read far off) -> its fitted
        Chamfer (metres)."""
        start, n = float(self.yaw), max(candidates, 1)
        best, best_yaw = None, start
        for k in range(n):
            self.yaw.fill_(start + 2 * math.pi * k / n)
            cd, _, _ = self.loss(gen)
            if best is None or cd < best:
                best, best_yaw = float(cd), start + 2 * math.pi * k / n
        self.yaw.fill_(best_yaw)
        return best

    def optimise(self, bar=None) -> list[float]:
        """Run the fitting stages (:data:`STAGES`) on this window -> the fitted Chamfer (mm) of every step."""
        st = FitState(
            gen=torch.Generator().manual_seed(self.s.seed),
            groups=[
                {"params": [self.z], "lr": self.s.lr},
                {"params": [self.beta], "lr": 0.0 if self.shape_fixed else self.s.lr_shape},
                {"params": [self.offset], "lr": self.s.lr_offset},
                {"params": [self.yaw], "lr": self.s.lr_yaw},
            ],
        )
        for stage in STAGES:
            st = stage(self, st, bar)
        return st.history

    def _probe_unfold(self, groups, iters: int, gen, bar):
        """Try each combination of the ``unfold`` joints kept or straightened (through the
        residual, at every knot) for ``iters`` steps on the residual alone, then keep, for each
        stretch of ``unfold_group_s`` seconds, the residual of the combination with the lowest
        Chamfer over its frames. -> (history of the best combination overall, a fresh optimiser)."""
        joints = unfold_joints(self.body, self.s.unfold_labels)
        swaps = swap_sets(self.body, self.s.swap_limbs)
        if not joints and not swaps:
            return [], torch.optim.Adam(groups)
        with torch.no_grad():
            tk = torch.linspace(0, 1, len(self.dpose))
            R = sixd_to_rotmat(self.prior.decoder(self.z[None], self.beta[None], tk[None]).pose6d[0])  # (K, J, 3, 3)
            straight = rotmat_to_axis_angle(R[:, joints].transpose(-1, -2))  # R @ exp(straight) = I
            swapped = []  # per limb pair: the residual that gives each joint its twin's mirrored rotation
            for limb, twins in swaps:
                fitted = R[:, twins] @ axis_angle_to_rotmat(self.dpose[:, twins])  # the twins as fitted so far
                swapped.append(rotmat_to_axis_angle(R[:, limb].transpose(-1, -2) @ mirror_x(fitted)))
        start = [v.detach().clone() for v in (self.dpose, self.dtrans)]
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
        tried = []
        for combo in range(2 ** (len(joints) + len(swaps))):  # probe_combinations
            with torch.no_grad():
                self.dpose.copy_(start[0])
                self.dtrans.copy_(start[1])
                for b, j in enumerate(joints):
                    if combo >> b & 1:
                        self.dpose[:, j] = straight[:, b]
                for b, ((limb, _), value) in enumerate(zip(swaps, swapped)):
                    if combo >> (len(joints) + b) & 1:
                        self.dpose[:, limb] = value
            # only the residual moves, so the combinations share everything else and can be merged
            opt = torch.optim.Adam([{"params": [self.dpose, self.dtrans], "lr": self.s.lr_residual}])
            with self.coarse():
                h = self._run(opt, iters, torch.Generator().manual_seed(seed), bar)
                with torch.no_grad():  # the same surface samples for every combination
                    per_frame = self.chamfer_per_frame(torch.Generator().manual_seed(seed))
            tried.append((per_frame, self.dpose.detach().clone(), self.dtrans.detach().clone(), h))
        cost = torch.stack([t[0] for t in tried])  # (C, n)
        K = len(self.dpose)
        group_of_knot = torch.floor(tk * self.dur / max(self.s.unfold_group_s, 1e-6) - 1e-6).clamp(min=0).long()
        group_of_frame = group_of_knot[torch.round(self.t_in.clamp(0, 1) * (K - 1)).long()]
        with torch.no_grad():
            for g in group_of_knot.unique():
                sel = group_of_frame == g
                c = int(cost[:, sel].sum(1).argmin()) if bool(sel.any()) else 0
                knots = group_of_knot == g
                self.dpose[knots] = tried[c][1][knots]
                self.dtrans[knots] = tried[c][2][knots]
        return tried[int(cost.sum(1).argmin())][3], torch.optim.Adam(groups)

    def _variables(self) -> list[torch.Tensor]:
        return [self.z, self.beta, self.offset, self.yaw]

    @torch.no_grad()
    def _set_variables(self, values: list[torch.Tensor]) -> None:
        for v, x in zip(self._variables(), values):
            v.copy_(x)

    def _probe_flips(self, groups, iters: int, recheck: int, gen, bar):
        """Fit ``iters`` steps from each front/back starting hypothesis (the encoder's two readings,
        or the decoded body and it turned by pi about its root); keep the one with the lower mean
        Chamfer over its last steps. When the heading search turned every start to one facing, the
        best start turned half-way round about its root (its trajectory kept) is fitted as well,
        so that a facing the other way is always compared. When the one kept beat the best
        hypothesis facing the other way by less than ``flip_recheck_margin``, both go on for
        ``recheck`` more steps and are compared again. -> (history of the one kept, its optimiser)."""

        def fit_start(i: int, headings: int) -> _Tried:
            self.start(i)
            if shaped and shaped[0] is not None:  # the shape read on the first start is every start's
                with torch.no_grad():
                    self.beta.copy_(shaped[0])
            if self.s.read_height:
                self.read_height()
            with self.coarse():
                cd = self.pick_heading(headings, gen)
                picked.append(float(self.yaw.detach()))
                if not shaped:
                    c = self.read_shape(self.s.shape_candidates)
                    cd = cd if c is None else c
                    shaped.append(None if c is None else self.beta.detach().clone())
                opt = torch.optim.Adam(groups)
                h = self._run(opt, iters, gen, bar)
            score = float(np.mean(h[-3:])) if h else cd * 1000
            return _Tried(score, self._snapshot(), opt, h, float(self.yaw.detach()) + self.flip)

        picked: list[float] = []  # the yaw each start's heading search chose
        shaped: list[torch.Tensor | None] = []  # the shape read on the first start (None: not read)
        tried = [fit_start(i, self.s.headings) for i in range(len(self.starts))]
        k = min(range(len(tried)), key=lambda i: tried[i].score)
        margin, rival = _margin(tried, k, self.rival_cos)
        if rival is None and len(tried) > 1:  # the heading search turned every start one way
            z0, _, offset, flip = self.starts[k]  # so the best one turned round about its root is fitted too
            self.starts.append((z0, picked[k], offset, flip + math.pi))
            if bar is not None:  # beyond the planned total
                bar.total += iters
            tried.append(fit_start(len(self.starts) - 1, 1))
            k = min(range(len(tried)), key=lambda i: tried[i].score)
            margin, rival = _margin(tried, k, self.rival_cos)
        if recheck > 0 and rival is not None and margin < self.s.flip_recheck_margin:
            if bar is not None:  # the runner-up's steps are beyond the planned total
                bar.total += recheck
            for t, i in ((tried[k], k), (tried[rival], rival)):
                self.start(i)
                self._set_variables(t.values)
                with self.coarse():
                    t.history = t.history + self._run(t.opt, recheck, gen, bar)
                t.score, t.values = float(np.mean(t.history[-3:])), self._snapshot()
            k = min((k, rival), key=lambda i: tried[i].score)
            margin, rival = _margin(tried, k, self.rival_cos)
        self.start(k)  # its flip and z0
        self.orientation_margin = margin
        self._set_variables(tried[k].values)
        base = max(tried[k].score, 1e-9)
        self.rivals = [
            (i, tried[i], (tried[i].score - tried[k].score) / base) for i in _rivals(tried, k, self.rival_cos)
        ]
        return tried[k].history, tried[k].opt

    def _snapshot(self) -> list[torch.Tensor]:
        return [v.detach().clone() for v in self._variables()]

    def _full_state(self) -> tuple:
        """Everything a fit changes: its variables, the residual, the start's flip and z0."""
        values = [v.detach().clone() for v in (*self._variables(), self.dpose, self.dtrans)]
        return values, self.flip, self.z0, self.use_residual

    @torch.no_grad()
    def _set_full_state(self, state: tuple) -> None:
        values, self.flip, self.z0, self.use_residual = state
        for v, x in zip((*self._variables(), self.dpose, self.dtrans), values):
            v.copy_(x)

    @torch.no_grad()
    def fit_score(self, draws: int = 4) -> float:
        """The fitted Chamfer (mm) at the current variables, averaged over ``draws`` fixed draws
        of surface samples (the same for every hypothesis compared)."""
        gen = torch.Generator().manual_seed(self.s.seed + 7919)
        return float(np.mean([float(self.loss(gen)[0]) for _ in range(draws)])) * 1000

    def _run_staged(
        self, opt, iters: int, gen, bar, decay: float = 1.0, average: float = 0.0, span: tuple[int, int] | None = None
    ) -> list[float]:
        """:meth:`_run` of the last stage's steps ``span`` (``(0, iters)`` if None): the steps
        before its fine part (``fine_last``, at least the averaged steps) on the probes' subset."""
        off, total = span if span is not None else (0, iters)
        fine = total
        if self.s.fine_last < 1:
            fine = max(math.ceil(self.s.fine_last * total), averaged_steps(average, total))
        n_coarse = min(max(total - fine - off, 0), iters)
        if not n_coarse:
            return self._run(opt, iters, gen, bar, decay, average, span)
        with self.coarse():
            hist = self._run(opt, n_coarse, gen, bar, decay, average, span=(off, total))
        if iters > n_coarse:
            hist += self._run(opt, iters - n_coarse, gen, bar, decay, average, span=(off + n_coarse, total))
        return hist

    def _run(
        self, opt, iters: int, gen, bar, decay: float = 1.0, average: float = 0.0, span: tuple[int, int] | None = None
    ) -> list[float]:
        """``iters`` optimiser steps -> the fitted Chamfer (mm) of each. With ``decay`` < 1 the
        learning rates fall along a half cosine from their values to ``decay`` times them (and are
        restored afterwards: the groups are shared with later optimisers). With ``average`` > 0 the
        variables end at their mean over that fraction (rounded up) of the last steps (Polyak
        averaging; the optimiser's moments stay those of the last step: for the last stage only).
        ``span`` = (offset, total): these steps are steps offset, offset + 1, ... of a schedule of
        ``total`` steps run in parts (the cosine and the averaged steps are the whole schedule's;
        only the part that ends it averages)."""
        hist, match, base = [], None, [g["lr"] for g in opt.param_groups]
        params = [p for g in opt.param_groups for p in g["params"]]
        off, total = span if span is not None else (0, iters)
        n_avg = averaged_steps(average, total) if off + iters == total else 0
        first_avg = max(total - n_avg, off)
        mean = None
        try:
            for i in range(iters):  # the samples and their pairs are kept for match_every steps
                j = off + i
                if decay < 1:
                    c = decay + (1 - decay) * 0.5 * (1 + math.cos(math.pi * j / max(total - 1, 1)))
                    for g, lr in zip(opt.param_groups, base):
                        g["lr"] = lr * c
                cd, total_loss, match = self.loss(gen, match if i % self.s.match_every else None)
                opt.zero_grad(set_to_none=True)
                total_loss.backward()
                opt.step()
                if n_avg and j >= first_avg:
                    with torch.no_grad():
                        k = j - first_avg
                        if mean is None:
                            mean = [p.detach().clone() for p in params]
                        else:
                            for m, p in zip(mean, params):
                                m.mul_(k / (k + 1)).add_(p.detach(), alpha=1 / (k + 1))
                hist.append(cd.item() * 1000)
                if bar is not None:
                    bar.update()
                    bar.set_postfix(chamfer_mm=f"{hist[-1]:.1f}")
            if mean is not None:
                with torch.no_grad():
                    for m, p in zip(mean, params):
                        p.copy_(m)
        finally:
            for g, lr in zip(opt.param_groups, base):
                g["lr"] = lr
        return hist


@dataclass
class _Tried:
    """A front/back start of the orientation probe: its score (mean fitted Chamfer of its last
    steps, mm), fitted variables, optimiser, per-step history (mm) and facing (radians)."""

    score: float
    values: list[torch.Tensor]
    opt: torch.optim.Optimizer
    history: list[float]
    facing: float


def _rivals(tried: list[_Tried], k: int, rival_cos: float) -> list[int]:
    """The best start of each facing other than start ``k``'s, best first: going down the starts
    by score, each one facing away (cosine of the angle between the facings under ``rival_cos``)
    from ``k`` and from every rival before it."""
    kept = [k]
    for i in sorted(range(len(tried)), key=lambda i: tried[i].score):
        if all(math.cos(tried[i].facing - tried[j].facing) < rival_cos for j in kept):
            kept.append(i)
    return kept[1:]


def _margin(tried: list[_Tried], k: int, rival_cos: float) -> tuple[float, int | None]:
    """How much better (relative Chamfer) start ``k`` is than the best start facing away from it
    (:func:`_rivals`), and that start's index (nan and None when every start faces its way)."""
    rivals = _rivals(tried, k, rival_cos)
    if not rivals:
        return float("nan"), None
    return (tried[rivals[0]].score - tried[k].score) / max(tried[k].score, 1e-9), rivals[0]


@dataclass
class FitState:
    """What one fitting stage of a window hands to the next (the fitted variables live on the
    :class:`WindowFit`): the random generator of the surface samples, the optimiser's parameter
    groups, the optimiser (its moments carry over from the orientation probe into the latent fit),
    the fitted Chamfer (mm) of every step so far and how far the refinement has gone."""

    gen: torch.Generator
    groups: list[dict]
    opt: torch.optim.Optimizer | None = None
    history: list[float] = field(default_factory=list)
    refined: int = 0
    """Steps of the refinement's run (after the unfold probe) done so far, of ``refine_total``."""
    refine_total: int = 0


def choose_orientation(f: WindowFit, st: FitState, bar) -> FitState:
    """Stage 1: from each front/back starting hypothesis, ``flip_probe_iters`` latent steps (the
    best heading of ``headings`` first, and no steps when ``iters`` is 0: the starts are then
    compared as they are); the lowest Chamfer goes on (without the probe: the best heading of the
    first start)."""
    probe = min(f.s.flip_probe_iters, f.s.iters)
    if f.s.flip_probe_iters > 0:  # with iters = 0 the starts are compared as they are (no steps)
        recheck = min(f.s.flip_recheck_iters, f.s.iters - probe)
        st.history, st.opt = f._probe_flips(st.groups, probe, recheck, st.gen, bar)
    else:
        if f.s.read_height:
            f.read_height()
        f.pick_heading(f.s.headings, st.gen)
        f.read_shape(f.s.shape_candidates)
        st.opt = torch.optim.Adam(st.groups)
    if f.s.read_drift:
        f.read_drift()
    return st


def fit_latent(f: WindowFit, st: FitState, bar) -> FitState:
    """Stage 2: the paper's fit (eq. 6) of z, beta, offset and yaw, up to ``iters`` steps in all
    (those the orientation probe ran on the start kept, its recheck included, count)."""
    n = max(f.s.iters - len(st.history), 0)
    if f.s.refine_iters <= 0:  # the last stage
        st.history += f._run_staged(st.opt, n, st.gen, bar, decay=f.s.lr_final)
    else:
        with f.coarse() if f.s.fine_last < 1 else contextlib.nullcontext():
            st.history += f._run(st.opt, n, st.gen, bar)
    return st


def averaged_steps(average: float, n: int) -> int:
    """How many of a stage's ``n`` last steps Polyak averaging (``average``, a fraction) covers."""
    return min(math.ceil(average * n), n)


def refine_split(s: CaptureSettings, unfold_steps: int) -> tuple[int, int]:
    """-> (steps of the refinement's run before the front/back confirmation, its steps in all),
    the run being the refinement's steps after the unfold probe's ``unfold_steps``; the part
    before the confirmation ends before the averaged steps begin."""
    n = max(s.refine_iters - unfold_steps, 0)
    n_avg = averaged_steps(s.average_last, n)
    return min(s.flip_confirm_iters, n - n_avg), n


def refine(f: WindowFit, st: FitState, bar) -> FitState:
    """Stage 3 (beyond the paper): the refinement, which also fits the smooth residual: the
    unfold probe, then the first ``flip_confirm_iters`` steps of its run (:func:`settle` runs the
    rest)."""
    if f.s.refine_iters > 0:
        f.use_residual = True
        st.groups.append({"params": [f.dpose, f.dtrans], "lr": f.s.lr_residual})
        h, st.opt = f._probe_unfold(st.groups, min(f.s.unfold_probe_iters, f.s.refine_iters), st.gen, bar)
        first, st.refine_total = refine_split(f.s, len(h))
        st.history += h + f._run_staged(
            st.opt, first, st.gen, bar, decay=f.s.lr_final, average=f.s.average_last, span=(0, st.refine_total)
        )
        st.refined = first
    return st


def confirm_orientation(f: WindowFit, st: FitState, bar) -> FitState:
    """Stage 4 (beyond the paper; in a patch only with ``patch_confirm``): each runner-up facing
    of the front/back probe (the best start of each other facing) that the kept one beat by less
    than ``flip_confirm_margin`` goes through the latent fit and the first steps of the
    refinement too, from where its probe left it, and the facing then nearest its points
    (:meth:`WindowFit.fit_score`) is kept; the margin becomes that of this comparison (the best
    against the next). A wrong facing can lead after the latent fit and fall behind once the
    residual lets both fit."""
    s = f.s
    rivals = [(k, r) for k, r, m in f.rivals if m < s.flip_confirm_margin]
    f.rivals = []
    if not rivals or s.iters == 0 or (f.is_patch and not s.patch_confirm):
        return st
    fits = [(f.fit_score(), f._full_state(), st)]
    for k, rival in rivals:
        if bar is not None:  # the runner-up's steps are beyond the planned total
            steps = stage_steps(s, 1, probe_combinations(f.body, s))
            bar.total += max(s.iters - len(rival.history), 0) + steps["refine"]
        f.start(k)
        f._set_variables(rival.values)
        with torch.no_grad():
            f.dpose.zero_()
            f.dtrans.zero_()
        f.use_residual = False
        if s.read_drift:
            f.read_drift()
        alt = FitState(gen=torch.Generator().manual_seed(s.seed + 1), groups=list(st.groups[:4]), opt=rival.opt)
        alt.history = list(rival.history)  # the groups: z, beta, offset, yaw (refine appends the residual's)
        alt = refine(f, fit_latent(f, alt, bar), bar)
        fits.append((f.fit_score(), f._full_state(), alt))
    fits.sort(key=lambda x: x[0])
    (best, state, kept), nxt = fits[0], fits[1][0]
    f._set_full_state(state)
    f.orientation_margin = (nxt - best) / max(best, 1e-9)
    return kept


def settle(f: WindowFit, st: FitState, bar) -> FitState:
    """Stage 5: the rest of the refinement's run, its last ``average_last`` of steps averaged."""
    if st.refine_total > st.refined:
        st.history += f._run_staged(
            st.opt,
            st.refine_total - st.refined,
            st.gen,
            bar,
            decay=f.s.lr_final,
            average=f.s.average_last,
            span=(st.refined, st.refine_total),
        )
        st.refined = st.refine_total
    return st


STAGES = (choose_orientation, fit_latent, refine, confirm_orientation, settle)
"""The fitting stages of a window, in order, between the encoder's initialisation
(:class:`WindowFit`) and the decoding (:func:`capture`)."""


def stage_steps(s: CaptureSettings, starts: int, unfold_combinations: int) -> dict[str, int]:
    """Optimiser steps of each stage of one window (the progress bar's units): the probes run
    their steps once per start (``starts``) or unfold combination."""
    probe = min(s.flip_probe_iters, s.iters)
    unfold = min(s.unfold_probe_iters, s.refine_iters) if unfold_combinations > 1 else 0
    first, run = refine_split(s, unfold)
    return {
        "choose_orientation": starts * probe,
        "fit_latent": s.iters - probe,
        "refine": unfold_combinations * unfold + first,
        "confirm_orientation": 0,  # only where the margin is small (the bar's total then grows)
        "settle": run - first,
    }


def unfold_joints(body, labels) -> list[int]:
    """Indices, into the body's modelled joints, of the joints whose semantic label is in ``labels``."""
    labels = set(labels)
    names = [body.joint_names[i] for i in body.modelled_indices]
    return [k for k, n in enumerate(names) if body.semantic.get(n) in labels]


SWAP_LIMBS = {"legs": ("hipjoint", "thigh", "shin", "foot", "toe"), "arms": ("collar", "upperarm", "forearm", "hand")}
"""The limb pairs ``swap_limbs`` may name, and their limb labels (:data:`primocap.data.jointmaps.LIMB_LABELS`)."""


def limb_twins(body, limb: str) -> tuple[list[int], list[int]]:
    """-> (the modelled joints of both limbs of a pair of :data:`SWAP_LIMBS`, each one's twin on
    the other side), indices into the body's modelled joints; joints without a twin are left out."""
    names = [body.joint_names[i] for i in body.modelled_indices]
    at = {body.semantic.get(n): k for k, n in enumerate(names)}
    joints, twins = [], []
    for a, b in (("l", "r"), ("r", "l")):
        for part in SWAP_LIMBS[limb]:
            if f"{a}_{part}" in at and f"{b}_{part}" in at:
                joints.append(at[f"{a}_{part}"])
                twins.append(at[f"{b}_{part}"])
    return joints, twins


def swap_sets(body, limbs) -> list[tuple[list[int], list[int]]]:
    """:func:`limb_twins` of each limb pair named (those the body has)."""
    return [jt for jt in (limb_twins(body, limb) for limb in limbs) if jt[0]]


def probe_combinations(body, s: CaptureSettings) -> int:
    """How many combinations the refinement's probe tries: each ``unfold`` joint kept or
    straightened, and each pair of ``swap_limbs`` as fitted or exchanged."""
    return 2 ** (len(unfold_joints(body, s.unfold_labels)) + len(swap_sets(body, s.swap_limbs)))


def knot_interp(values: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear interpolation of ``values`` (K, ...) on K uniform knots over [0, 1] at
    normalised times ``t`` (T,) -> (T, ...); constant beyond the ends."""
    k = values.shape[0]
    x = t.clamp(0, 1) * (k - 1)
    i0 = x.floor().long().clamp(0, k - 2)
    w = (x - i0.to(x.dtype)).reshape(-1, *([1] * (values.dim() - 1)))
    return values[i0] * (1 - w) + values[i0 + 1] * w


def blend_weights(t: np.ndarray, windows: list[tuple[float, float]], overlap_s: float) -> np.ndarray:
    """(W, T) cross-fade weights: ramps of width ``overlap_s`` at inner window borders, zero outside."""
    W = np.zeros((len(windows), len(t)))
    for k, (a, b) in enumerate(windows):
        w = np.ones_like(t)
        if k > 0:
            w = np.minimum(w, np.clip((t - a) / max(overlap_s, 1e-6), 0, 1))
        if k < len(windows) - 1:
            w = np.minimum(w, np.clip((b - t) / max(overlap_s, 1e-6), 0, 1))
        inside = (t >= a - 1e-9) & (t <= b + 1e-9)
        W[k] = np.where(inside, np.maximum(w, 1e-6), 0)
    return W / W.sum(0, keepdims=True).clip(1e-12)


def poor_stretch(t: np.ndarray, cost: np.ndarray, ratio: float, min_s: float) -> tuple[int, int] | None:
    """The longest run of consecutive frames whose ``cost`` exceeds ``ratio`` x the median
    cost, as (first, last) frame indices, if it spans at least ``min_s`` seconds (its frames'
    times ``t``, plus the median frame spacing); None otherwise."""
    t, cost = np.asarray(t, np.float64), np.asarray(cost, np.float64)
    if len(t) < 3 or ratio <= 0:
        return None
    dt = float(np.median(np.diff(t)))
    bad = cost > ratio * float(np.median(cost))
    best, first = None, None
    for i, b in enumerate(np.append(bad, False)):
        if b and first is None:
            first = i
        elif not b and first is not None:
            if best is None or i - first > best[1] - best[0] + 1:
                best = (first, i - 1)
            first = None
    if best is None or t[best[1]] - t[best[0]] + dt < min_s - 1e-9:
        return None
    return best


def patch_span(a: float, b: float, t0: float, t1: float, length: float) -> tuple[float, float] | None:
    """The window (seconds) that fits the stretch [t0, t1] of window [a, b] again: ``length``
    long (the stretch's length if longer) and centred on it, moved inside [a, b]; None if that
    would be more than 80 % of [a, b] (a patch no shorter than the window it patches)."""
    span = max(length, t1 - t0)
    if span > 0.8 * (b - a):
        return None
    a2 = min(max(a, 0.5 * (t0 + t1) - 0.5 * span), b - span)
    return a2, a2 + span


def patch_weights(
    t: np.ndarray, a: float, b: float, ramps: tuple[float, float], t_first: float, t_last: float
) -> np.ndarray:
    """(T,) the weight of a patch over [a, b] at times ``t``: 1 inside, rising from 0 over
    ``ramps[0]`` seconds from ``a`` and falling to 0 over ``ramps[1]`` seconds to ``b``, at each
    end that is not the input's (``t_first``, ``t_last``)."""
    t = np.asarray(t, np.float64)
    w = np.ones_like(t)
    if a > t_first + 1e-9:
        w = np.minimum(w, np.clip((t - a) / max(ramps[0], 1e-6), 0, 1))
    if b < t_last - 1e-9:
        w = np.minimum(w, np.clip((b - t) / max(ramps[1], 1e-6), 0, 1))
    return np.where((t >= a - 1e-9) & (t <= b + 1e-9), w, 0.0)


def patch_weights_of(g: WindowFit, t: np.ndarray, seq) -> np.ndarray:
    """(T,) :func:`patch_weights` of patch fit ``g`` (its ``blend`` span and ramps) at times ``t``
    of the input ``seq``."""
    return patch_weights(t, *g.blend, g.patch_ramps, seq.timestamps[0], seq.timestamps[-1])


def plan_patch(f: WindowFit, cost: np.ndarray, make_fit, s: CaptureSettings, seq, length: float) -> WindowFit | None:
    """The patch of window ``f``'s poorest stretch (:func:`poor_stretch` of its per-frame fitted
    Chamfer ``cost``) in a window of ``length`` seconds, unfitted, with ``f``'s body shape
    (``make_fit(frames, a, b)`` -> an unfitted :class:`WindowFit`; the stretch's end times are
    ``g.stretch``); None where there is no such stretch or no room for a patch. The patch reaches
    a frame beyond each end of the stretch (inside the window), so the first fit can hand over to
    it where it still fits, before (and after) the stretch."""
    t = seq.timestamps[f.idx]
    run = poor_stretch(t, cost, s.patch_ratio, s.patch_min_s)
    if run is None:
        return None
    t0, t1 = float(t[run[0]]), float(t[run[1]])
    dt = float(np.median(np.diff(t)))
    b = f.t_a + f.dur
    span = patch_span(f.t_a, b, max(t0 - dt, f.t_a), min(t1 + dt, b), length)
    if span is None:
        return None
    idx = f.idx[(t >= span[0] - 1e-9) & (t <= span[1] + 1e-9)]
    if len(idx) < 2:
        return None
    g = make_fit(idx, *span)
    with torch.no_grad():  # the body's shape stays the window's: the capture decodes one body
        g.beta.copy_(f.beta)
    g.is_patch = True
    g.stretch, g.span = (t0, t1), span
    return g


def finish_patch(f: WindowFit, g: WindowFit, s: CaptureSettings, seq) -> WindowFit:
    """Patch ``g`` of window ``f`` (:func:`plan_patch`), fitted -> ``g`` with its ``blend`` span
    (seconds) and ramps, and its ``patch_gain``: the fraction by which it lowers the fitted Chamfer
    of its frames against ``f`` (both on the patch's points, weighted as blended). The patch is
    blended in from the frame before the stretch where its body is nearest the first fit's (a
    frame spacing's ramp centred there), and back likewise after it (where the stretch does not
    reach the patch's end)."""
    (t0, t1), span = g.stretch, g.span
    ts = seq.timestamps[g.idx]
    dt = float(np.median(np.diff(seq.timestamps[f.idx])))
    with torch.no_grad():  # the hand-overs: where the two fits agree best, outside the stretch
        bodies = [
            h.body(f.beta[None], *h.decode(torch.as_tensor((ts - h.t_a) / h.dur, dtype=torch.float32))).vertices
            for h in (f, g)
        ]
        gap = (bodies[0] - bodies[1]).norm(dim=-1).mean(-1).double().numpy()  # (n,) metres
    left, right = np.nonzero(ts < t0 - 1e-9)[0], np.nonzero(ts > t1 + 1e-9)[0]
    a_blend = max(span[0], ts[left[np.argmin(gap[left])]] - dt / 2) if len(left) else span[0]
    b_blend = min(span[1], ts[right[np.argmin(gap[right])]] + dt / 2) if len(right) else span[1]
    g.blend, g.patch_ramps = (float(a_blend), float(b_blend)), (dt, dt)
    w = patch_weights_of(g, ts, seq)
    with torch.no_grad():
        c_g = g.chamfer_per_frame(torch.Generator().manual_seed(s.seed)).double().numpy()
        t_f = torch.as_tensor((ts - f.t_a) / f.dur, dtype=torch.float32)
        with f.on_points(g.fit_pad, g.fit_len, g.fit_trees, f.samples):
            c_f = f.chamfer_per_frame(torch.Generator().manual_seed(s.seed), t_norm=t_f).double().numpy()
    g.patch_gain = 1 - float((w * c_g).sum() / max(float((w * c_f).sum()), 1e-12))
    g.release()
    return g


@torch.no_grad()
def decode_blend(parts: list[tuple[WindowFit, np.ndarray]], t: np.ndarray, beta: torch.Tensor):
    """Fits decoded at times ``t`` (T,) seconds with the body shape ``beta`` and cross-faded in
    6D: each part is a fit and its weights (T,), summing to 1 over the parts (a fit is decoded
    only where its weight is positive) -> rotations (T, J, 3, 3) and translations (T, 3)."""
    J = parts[0][0].body.num_joints
    acc6, acct = torch.zeros(len(t), J, 6), torch.zeros(len(t), 3)
    for f, w in parts:
        sel = np.nonzero(w > 0)[0]
        if len(sel) == 0:
            continue
        R, T = f.decode(torch.as_tensor((t[sel] - f.t_a) / f.dur, dtype=torch.float32), beta=beta)
        wt = torch.as_tensor(w[sel], dtype=torch.float32)
        acc6[sel] += wt[:, None, None] * rotmat_to_6d(R)
        acct[sel] += wt[:, None] * T
    return sixd_to_rotmat(acc6), acct


def capture(
    seq: PointCloudSequence,
    prior,
    encoder,
    norm: Normalisation,
    body,
    body_full,
    s: CaptureSettings,
    out_timestamps: np.ndarray,
    progress: bool = True,
    floor: Plane | None = None,
) -> CaptureResult:
    """Capture ``seq`` and decode at ``out_timestamps`` (seconds, inside the input span).

    ``floor``: the ground plane under the person (in the frame of ``seq``, e.g. found by
    :class:`primocap.geometry.scene.SceneCleaner`); with ``floor_weight`` the body is kept above it.

    ``encoder=None`` starts every window from z = 0 (the prior's mean) instead of the
    point-cloud encoder's prediction."""
    t_start = time.time()
    if s.iters < 0:
        raise PrimocapError(f"--iters must be >= 0, got {s.iters}")
    if s.refine_iters < 0:
        raise PrimocapError(f"--refine-iters must be >= 0, got {s.refine_iters}")
    if s.flip_probe_iters < 0:
        raise PrimocapError(f"flip_probe_iters must be >= 0, got {s.flip_probe_iters}")
    if s.heading_readings not in (2, 4):
        raise PrimocapError(f"--heading-readings must be 2 or 4, got {s.heading_readings}")
    if s.shape_candidates != 0 and s.shape_candidates < 3:
        raise PrimocapError(f"--shape-candidates must be 0 (off) or >= 3, got {s.shape_candidates}")
    if s.heading_turns < 1:
        raise PrimocapError(f"--heading-turns must be >= 1, got {s.heading_turns}")
    if s.flip_recheck_iters < 0:
        raise PrimocapError(f"flip_recheck_iters must be >= 0, got {s.flip_recheck_iters}")
    if not s.flip_recheck_margin >= 0:
        raise PrimocapError(f"flip_recheck_margin must be >= 0, got {s.flip_recheck_margin}")
    if not s.flip_confirm_margin >= 0:
        raise PrimocapError(f"flip_confirm_margin must be >= 0, got {s.flip_confirm_margin}")
    if s.flip_confirm_iters < 0:
        raise PrimocapError(f"flip_confirm_iters must be >= 0, got {s.flip_confirm_iters}")
    if not s.floor_weight >= 0:
        raise PrimocapError(f"--floor-weight must be >= 0, got {s.floor_weight}")
    if not 0.0 < s.points_weight < 1.0:
        raise PrimocapError(f"points_weight must be in (0, 1), got {s.points_weight}")
    if s.reverse_samples is not None and s.reverse_samples < 1:
        raise PrimocapError(f"--reverse-samples must be >= 1 (or None: all samples), got {s.reverse_samples}")
    if s.probe_points is not None and s.probe_points < 1:
        raise PrimocapError(f"--probe-points must be >= 1 per frame, got {s.probe_points}")
    if not 0.0 < s.fine_last <= 1.0:
        raise PrimocapError(f"--fine-last must be in (0, 1] (a fraction of the steps), got {s.fine_last}")
    if s.match_every < 1:
        raise PrimocapError(f"--match-every must be >= 1 step, got {s.match_every}")
    if not 0.0 < s.lr_final <= 1.0:
        raise PrimocapError(f"--lr-final must be in (0, 1] (a fraction of the rates), got {s.lr_final}")
    if not 0.0 <= s.average_last <= 1.0:
        raise PrimocapError(f"--average-last must be in [0, 1] (a fraction of the steps), got {s.average_last}")
    if not (s.patch_ratio == 0 or s.patch_ratio > 1):
        raise PrimocapError(f"--patch-ratio must be 0 (off) or > 1 (a multiple of the median), got {s.patch_ratio}")
    if not (s.patch_min_s > 0 and len(s.patch_window_s) > 0 and min(s.patch_window_s) > 0):
        raise PrimocapError(
            f"--patch-min-s and --patch-window-s must be > 0 seconds, got {s.patch_min_s} and {s.patch_window_s}"
        )
    if not 0 <= s.patch_gain < 1:
        raise PrimocapError(f"--patch-gain must be in [0, 1) (a fraction of the Chamfer), got {s.patch_gain}")
    if s.unfold_probe_iters < 0:
        raise PrimocapError(f"unfold_probe_iters must be >= 0, got {s.unfold_probe_iters}")
    if not s.unfold_group_s > 0:
        raise PrimocapError(f"unfold_group_s must be > 0 seconds, got {s.unfold_group_s}")
    from primocap.data.jointmaps import SEMANTIC_LABELS

    if s.robust not in ("none", "trim", "huber"):
        raise PrimocapError(f"--robust must be none, trim or huber, got {s.robust!r}")
    for lab in s.unfold_joints:  # a body without one of these joints just has nothing to unfold there
        if lab not in SEMANTIC_LABELS:
            raise PrimocapError(f"unknown unfold label {lab!r}; the semantic labels are {', '.join(SEMANTIC_LABELS)}")
    for limb in s.swap_limbs:
        if limb not in SWAP_LIMBS:
            raise PrimocapError(f"unknown swap_limbs entry {limb!r}; the limb pairs are {', '.join(SWAP_LIMBS)}")
    if len(set(s.unfold_joints)) > 4:
        raise PrimocapError(f"at most 4 unfold joints (2^k combinations are tried), got {len(set(s.unfold_joints))}")
    torch.manual_seed(s.seed)
    for p in list(prior.parameters()) + (list(encoder.parameters()) if encoder is not None else []):
        p.requires_grad_(False)
    windows = plan_windows(seq.timestamps, s.window_s, s.overlap_s)
    frames = [np.nonzero((seq.timestamps >= a - 1e-9) & (seq.timestamps <= b + 1e-9))[0] for a, b in windows]
    for (a, b), idx in zip(windows, frames):  # check every window before spending time on any
        if len(idx) < 2:
            raise PrimocapError(
                f"window [{a:.2f}, {b:.2f}] s holds fewer than 2 frames; the input is too sparse in time"
            )
    total_iters = s.iters + s.refine_iters
    steps = stage_steps(s, start_count(encoder, s), probe_combinations(body, s))
    bar_iters = sum(steps.values())
    bar = tqdm(
        total=len(windows) * bar_iters,
        desc="capture",
        unit="it",
        disable=True if not progress or total_iters == 0 else None,
    )
    fits, init, final, hist = [], [], [], []

    def make_fit(idx, a, b) -> WindowFit:
        f = WindowFit(prior, encoder, body, norm, seq, idx, a, b, s, floor)
        f.idx = idx
        return f

    def fit_window(job) -> tuple:
        """Fit one window and its patch -> (fit, Chamfer before and after (mm), history, patch or None)."""
        k, (a, b), idx = job
        wgen = torch.Generator().manual_seed(s.seed + 1000 * k)  # the reported Chamfer's samples
        f = make_fit(idx, a, b)
        before = f.chamfer_mm(body_full, wgen)
        h = f.optimise(bar)
        after = f.chamfer_mm(body_full, wgen) if total_iters else before
        best = None  # a patch of each length; the one whose blend fits the window's points best
        if s.patch_ratio > 0 and total_iters:
            with torch.no_grad():
                cost = f.chamfer_per_frame(torch.Generator().manual_seed(s.seed)).double().numpy()
            planned = [g for g in (plan_patch(f, cost, make_fit, s, seq, L) for L in s.patch_window_s) if g]
            if bar is not None:  # beyond the planned total
                bar.total += sum(
                    sum(stage_steps(s, len(g.starts), probe_combinations(g.body, s)).values()) for g in planned
                )
            side_by_side(lambda g: g.optimise(bar), planned)  # the patches' fits are independent
            for g in planned:
                finish_patch(f, g, s, seq)
                if g.patch_gain < s.patch_gain:
                    continue
                r = patch_weights_of(g, seq.timestamps[idx], seq)
                c = f.chamfer_mm(body_full, torch.Generator().manual_seed(s.seed), g, r)
                if best is None or c < best[1]:
                    best = (g, c)
        f.release()
        return_freed_memory()
        return f, before, h, after if best is None else best[1], None if best is None else best[0]

    # windows side by side (as many as torch has threads; a lone window's patches side by side),
    # each dropping its points once fitted, so that what capture adds to the input grows far
    # slower than the input (benchmarks/bench_memory.py)
    jobs, side = [(k, w, idx) for k, (w, idx) in enumerate(zip(windows, frames))], max(1, torch.get_num_threads())
    patches: list[WindowFit] = []  # shorter windows fitted again over a poor stretch (patch_ratio)
    for j in range(0, len(jobs), side):
        for f, before, h, after, patch in side_by_side(fit_window, jobs[j : j + side]):
            fits.append(f)
            init.append(before)
            hist.append(h)
            final.append(after)
            if patch is not None:
                patches.append(patch)
    bar.close()
    nfr = np.array([len(f.idx) for f in fits], dtype=np.float64)
    shape = (
        torch.stack([f.beta.detach() for f in fits])
        .mul(torch.as_tensor(nfr / nfr.sum(), dtype=torch.float32)[:, None])
        .sum(0)
    )
    # decode every window at the output times it covers, cross-fade in 6D
    t_out = np.clip(np.asarray(out_timestamps, dtype=np.float64), seq.timestamps[0], seq.timestamps[-1])
    Wt = blend_weights(t_out, windows, s.overlap_s)
    for g in patches:  # each patch takes over its span from what is blended before it
        r = patch_weights_of(g, t_out, seq)
        Wt = np.concatenate([Wt * (1 - r), r[None]])
    rot, acct = decode_blend(list(zip(fits + patches, Wt)), t_out, shape)
    for f, kind in [(f, "window") for f in fits] + [(g, "patch") for g in patches]:
        a, b = f.t_a, f.t_a + f.dur
        if f.orientation_margin < s.margin_warn:
            warnings.warn(
                f"{kind} [{a:.2f}, {b:.2f}] s: the front/back orientation kept beat the other by only "
                f"{100 * f.orientation_margin:.1f} % in Chamfer; the body may be fitted back to front",
                stacklevel=2,
            )
    return CaptureResult(
        timestamps=t_out,
        rotations=rot.numpy(),
        trans=acct.numpy(),
        shape=shape.numpy(),
        latents=torch.stack([f.z.detach() for f in fits]).numpy(),
        window_starts=np.array([a for a, _ in windows]),
        window_ends=np.array([b for _, b in windows]),
        chamfer_mm_init=float(np.average(init, weights=nfr)),
        chamfer_mm=float(np.average(final, weights=nfr)),
        seconds=time.time() - t_start,
        frames_in=seq.num_frames,
        history=hist,
        orientation_margin=np.array([f.orientation_margin for f in fits]),
        patches=np.array([[*g.blend, g.patch_gain] for g in patches]).reshape(-1, 3),
    )


def output_timestamps(seq: PointCloudSequence, fps: float | None, timestamps: np.ndarray | None) -> np.ndarray:
    if timestamps is not None:
        t = np.asarray(timestamps, dtype=np.float64)
        if t.ndim != 1 or len(t) == 0 or not np.all(np.isfinite(t)):
            raise PrimocapError("output timestamps must be a non-empty list of finite seconds")
        return np.clip(t, seq.timestamps[0], seq.timestamps[-1])
    if fps is None or not (fps > 0 and math.isfinite(fps)):
        raise PrimocapError(f"--fps must be positive, got {fps}")
    n = int(math.floor((seq.timestamps[-1] - seq.timestamps[0]) * fps + 1e-6)) + 1
    return seq.timestamps[0] + np.arange(n) / fps


def result_arrays(
    res: CaptureResult, body, settings: CaptureSettings, source: str, licence: str, fps: float | None
) -> dict:
    from primocap.geometry.rotations import rotmat_to_axis_angle

    poses = rotmat_to_axis_angle(torch.as_tensor(res.rotations, dtype=torch.float64)).reshape(len(res.timestamps), -1)
    return dict(
        timestamps=res.timestamps,
        mocap_framerate=np.array(float(fps) if fps else float("nan")),
        body_model=np.array(body.body_id),
        joint_names=np.array(body.joint_names),
        shape=res.shape,
        rotations=res.rotations.astype(np.float32),
        poses=poses.numpy().astype(np.float32),
        trans=res.trans.astype(np.float32),
        latents=res.latents,
        window_starts=res.window_starts,
        window_ends=res.window_ends,
        chamfer_mm_init=np.array(res.chamfer_mm_init),
        chamfer_mm=np.array(res.chamfer_mm),
        settings=np.array(json.dumps(asdict(settings))),
        source=np.array(source),
        licence=np.array(licence),
        frames_in=np.array(res.frames_in),
        seconds=np.array(res.seconds),
        orientation_margin=np.asarray(res.orientation_margin if res.orientation_margin is not None else [], np.float32),
        patches=np.asarray(res.patches if res.patches is not None else np.zeros((0, 3)), np.float32),
    )

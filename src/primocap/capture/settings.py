"""The options of a capture (:func:`primocap.capture.capture.capture`), apart from the code that
runs it, so that the command line can build them without importing the capture's dependencies."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class CaptureSettings:
    """Options of :func:`capture`."""

    iters: int = 40
    """Adam iterations per window on (z, beta) (0 with refine_iters 0: encoder initialisation only)."""
    lr: float = 0.03
    """Learning rate for the latent primitives."""
    lr_shape: float = 0.02
    lr_offset: float = 0.005
    lr_yaw: float = 0.01
    """Learning rate of a global turn about the vertical (radians), beyond the paper."""
    headings: int = 4
    """Global turns, evenly spaced from the starting heading (the encoder's reading, or 0), tried
    before optimising (the best by Chamfer is kept); 1 to disable."""
    flip_probe_iters: int = 20
    """Beyond the paper: the latent fit is started from each front/back hypothesis, the encoder's
    two readings (an encoder that reads the heading; see ``flip_first_reading`` for a third) or
    the body as decoded and turned half-way round about its own vertical axis (its trajectory
    kept), for this many iterations each; the lowest Chamfer goes on. Guards against front/back
    flips, e.g. a person walking backwards that the encoder reads as walking forwards (0: the
    encoder's first reading, or the body as decoded). With ``iters`` 0 (the encoder alone) the
    hypotheses are compared by Chamfer as they start, without steps."""
    flip_first_reading: bool = True
    """With an encoder that reads the heading, also start from its first reading with the body
    turned half-way round about its root and the trajectory kept (a person walking backwards,
    whom the encoder reads as walking forwards the other way)."""
    read_drift: bool = True
    """Beyond the paper: once the orientation is chosen (with the encoder alone too), the
    decoded path is tilted in time so that the body's median follows the points' median over
    the window (a horizontal drift, a least-squares line): the prior decodes a walk at the pace
    its code holds, which can be slower. The fits fit the drift with the offset either way (off:
    it starts at 0)."""
    read_height: bool = True
    """Beyond the paper: each starting hypothesis of a window is first moved vertically so that
    the body's median height, over the window's frames, is the points' (medians: robust to
    outliers and clutter). The encoder reads a person's height above the floor from the clouds'
    shape and has only seen people on the floor; one standing on a platform it places up to
    0.35 m too low (docs/experiments.md). Off: the encoder's height."""
    shape_candidates: int = 0
    """Beyond the paper, an option for people far from the mean height (0: off, the fits start
    from the mean body): the body height is read from the points on the first starting hypothesis
    of each window, before the fit, as the best by Chamfer of this many heights (>= 3) spread over
    the body model's range (Anny: 1.13 m to 2.15 m tall; each moved to the points' height) and
    refined between its neighbours. Bodies without a height control (SMPL) ignore it. With the
    encoder alone it is far better for people of 1.29 m or 1.98 m, a little worse at the mean
    height (the read also makes up for pose errors); the fits estimate the shape either way
    (docs/experiments.md)."""
    heading_readings: int = 4
    """With an encoder that reads the heading: how many of its readings start the front/back
    probe, 2 (the heading read and the opposite one) or 4 (also the two quarter turns between
    them, each read again with the clouds turned to it: for a window the encoder reads a quarter
    turn off, such as one in which the person turns round). Starts then count as rivals when they
    face more than 180 / ``heading_readings`` degrees apart."""
    heading_turns: int = 1
    """With an encoder that reads the heading: read it from this many copies of the window's
    clouds, turned about the vertical by equal steps round the circle (each with its own random
    subset of points), and take the mean of the readings turned back (1: one reading)."""
    flip_recheck_iters: int = 20
    """When the front/back probe's winner beat the best hypothesis facing the other way by less
    than ``flip_recheck_margin``, both go on for this many more latent steps before one is kept
    (taken from the latent fit's ``iters``; the runner-up's steps are extra). A near tie after the
    probe's first steps is often decided by the next ones (0: keep the first comparison)."""
    flip_recheck_margin: float = 0.1
    """The front/back margin (a fraction of the winner's Chamfer) under which the probe rechecks
    (a wrong facing has been seen to win the first comparison by 8 %)."""
    flip_confirm_margin: float = 0.25
    """When the front/back hypothesis kept (after the probe and its recheck) beat the best one
    of another facing by less than this fraction of its Chamfer, that facing is carried through
    the latent fit and the first ``flip_confirm_iters`` steps of the refinement as well (each such
    facing, with ``heading_readings`` 4), and the facing then nearest its points goes on. A wrong
    facing has been seen to lead by 13 % after the probe and fall 16 % behind 20 steps into the
    refinement (docs/experiments.md; 0: off)."""
    flip_confirm_iters: int = 20
    """Refinement steps (after the unfold probe) both facings run before the confirmation
    compares them (``flip_confirm_margin``); never into the averaged steps (``average_last``).
    Without a refinement they are compared at the end of the latent fit."""
    margin_warn: float = 0.05
    """Warn (stderr) when the front/back hypothesis kept beat the other by less than this
    fraction of its Chamfer: the orientation of that window is then not to be trusted."""
    window_s: float = 4.0
    """Window length for long inputs, seconds."""
    overlap_s: float = 1.0
    """Overlap between consecutive windows, seconds (cross-faded)."""
    encoder_points: int = 1000
    """Points per frame given to the point-cloud encoder (random subset of larger clouds; it was
    trained on 256 per frame but reads more points better: see docs/experiments.md)."""
    fit_points: int = 1000
    """Points per frame used in the Chamfer fit (random subset of larger clouds)."""
    surface_samples: int = 2000
    """Area-uniform samples on the decimated body per frame."""
    reverse_samples: int | None = 500
    """How many of the surface samples (the first, a random subset) enter the body-to-points
    direction of the fitted Chamfer, each a nearest-point query (None, or more than there are:
    all of them). That direction weighs 1 - points_weight (the value: docs/experiments.md)."""
    probe_points: int | None = 250
    """The front/back and unfold probes compare their hypotheses on this many of each frame's
    fitted points (a random subset) and surface samples in proportion: a cheaper
    ranking (a quarter of the searches at 1000 points), with the same errors on
    validation clips (docs/experiments.md). None: the fit's points and samples."""
    fine_last: float = 1.0
    """For speed: only this fraction (rounded up, and never fewer than the averaged steps) of the
    last fitting stage's steps (the refinement's run, or the latent fit without one) fit all of
    ``fit_points`` and ``surface_samples``; the fitting steps before them (the latent fit's, the
    refinement's first ones, a runner-up facing's) fit the probes' subset (``probe_points``).
    1: every fitting step on all the fit's points (the probes excepted). 0.5 took 27 % less time
    at 1000 points and cost 2 mm per-vertex on validation clips (docs/experiments.md)."""
    match_every: int = 1
    """Each optimiser step draws fresh surface samples and finds their nearest-neighbour pairs
    with the points (most of a step's cost on CPU); with k > 1, the samples and pairs are kept
    for k steps (the samples move with the body, their distances are recomputed), as ICP keeps
    its correspondences. 1: every step (the exact Chamfer)."""
    patch_ratio: float = 1.3
    """Beyond the paper: after a window is fitted, the longest stretch of its frames (at least
    ``patch_min_s`` long) whose fitted Chamfer exceeds this multiple of the window's median is
    fitted again, from the encoder with every probe, in a window of ``patch_window_s`` seconds
    around it; that fit replaces the first one there (cross-faded between the patch's ends and
    the stretch's, where the first fit still fits) when it fits its frames at least ``patch_gain`` better. A
    long window can settle in a local minimum over part of its span (a turn missed at its end);
    a shorter window fits that part on its own (docs/experiments.md; 0: off)."""
    patch_min_s: float = 0.5
    """Shortest stretch (seconds, frame spacing included) that ``patch_ratio`` fits again."""
    patch_window_s: tuple[float, ...] = (1.0, 2.0)
    """Lengths (seconds) of the windows that fit a poor stretch again, each tried (longer when the
    stretch, with a frame on each side, is; never beyond the window it patches, and none when it
    would be most of it); of those that pass ``patch_gain``, the one whose blend fits the window's
    points best is kept. A short patch fits a short stretch on its own, a longer one keeps to the
    prior's shortest training windows (2 s); each won on one clip (docs/experiments.md)."""
    patch_confirm: bool = False
    """Whether the patch windows also run the front/back confirmation (``flip_confirm_margin``):
    on the sample clip's patched windows it changed no patch and took 11 % of the time
    (docs/experiments.md)."""
    patch_gain: float = 0.1
    """The fraction by which the patch must lower the fitted Chamfer of its frames (weighted as
    it is blended in) to be kept."""
    report_points: int = 5000
    """Points per frame (random subset of larger clouds) and samples on the full body per frame
    behind the reported Chamfer before and after the fit (``chamfer_mm_init``, ``chamfer_mm``)."""
    robust: Literal["none", "trim", "huber"] = "none"
    """Robust Chamfer for noisy or partial clouds: trim (keep the 90% closest pairs per direction)
    or huber (2 cm)."""
    points_weight: float = 0.85
    """Share of the input-points-to-body direction in the fitted Chamfer, in (0, 1); the
    body-to-points direction gets the rest (0.5: the symmetric Chamfer of eq. 6). Weighting the
    points that the body leaves unexplained pulls folded limbs out (docs/experiments.md)."""
    floor_weight: float = 0.0
    """Weight of the mean depth (metres) of the body's surface samples below the floor, where a
    floor is known (``capture --crop`` finds one in the points); 0: off. Not tuned yet."""
    latent_weight: float = 1e-3
    """Weight of ||z - z_init||^2 / (m D) keeping the fit near the prior's manifold."""
    refine_iters: int = 140
    """Beyond the paper: after the latent fit, this many Adam iterations that also optimise a
    temporally smooth residual (per-joint rotation vectors and a root offset on knots every
    ``knot_s`` seconds, linearly interpolated) on top of the decoded motion (0: the paper's fit)."""
    knot_s: float = 0.1
    """Knot spacing of the residual, seconds (never finer than the input frame spacing)."""
    lr_residual: float = 0.02
    """Adam learning rate of the residual (radians, and metres / 10 for the offset)."""
    lr_final: float = 1.0
    """The learning rates of the window's last fitting stage (the refinement, or the latent fit
    without one) fall along a half cosine to this fraction of their values over its steps, so the
    fit settles instead of jittering by a step's size around its minimum (1: constant rates)."""
    average_last: float = 0.5
    """The refinement ends at the mean of its variables over this fraction (rounded up) of its
    steps after the unfold probe (Polyak averaging: the jitter of a constant rate averages out,
    so the same cloud given in another frame gives the same capture, and the fit lands nearer
    the minimum; chosen on validation clips, docs/experiments.md; 0: the variables of the last
    step). The latent fit, far from converged in its steps, is not averaged."""
    residual_weight: float = 1e-4
    """Weight of the mean squared residual rotation (rad^2)."""
    smooth_weight: float = 1e-2
    """Weight of the mean squared second difference of the residual between knots (chosen on
    validation clips, docs/experiments.md)."""
    unfold: bool = True
    """Beyond the paper: at the start of the refinement, each of the ``unfold_joints`` is tried
    both as fitted and straightened (its rotation set to the rest pose at every knot, through the
    residual); each of the 2^k combinations runs ``unfold_probe_iters`` steps and, per stretch of
    ``unfold_group_s`` seconds, the one with the lowest Chamfer over its frames goes on. Guards
    against a forearm folded back onto the upper arm while the real one hangs or points away."""
    unfold_joints: tuple[str, ...] = ("l_forearm", "r_forearm")
    """The joints ``unfold`` tries straightened (semantic labels, see
    :class:`primocap.body.base.BodyModel`; labels the body lacks are skipped; at most 4)."""
    swap_limbs: tuple[str, ...] = ("legs",)
    """Beyond the paper: the unfold probe also tries each of these limb pairs (``legs``, hip to
    toe; ``arms``, collar to hand) exchanged, each joint given its twin's rotation mirrored
    through the body's sagittal plane (through the residual), every combination with and
    without, per stretch: guards against a gait fitted with the left and right legs swapped.
    Each pair doubles the probe's combinations (chosen on validation clips,
    docs/experiments.md; empty: off)."""
    unfold_probe_iters: int = 6
    """Steps each unfold combination runs (on the residual alone) before they are compared."""
    unfold_group_s: float = 0.5
    """The unfold combinations are compared, and the best kept, per stretch of this many seconds."""
    seed: int = 0

    @property
    def unfold_labels(self) -> tuple[str, ...]:
        """The joints the unfold probe tries (none when ``unfold`` is off)."""
        return self.unfold_joints if self.unfold else ()

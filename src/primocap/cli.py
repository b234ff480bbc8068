"""The ``primocap`` command line: a thin layer over typed dataclass configs (tyro).

``primocap COMMAND [SUBCOMMAND] ARGS``; ``primocap COMMAND --help`` lists each option with
its documentation. Errors in what the user gave are printed as one line (``--debug`` shows
the traceback) and exit with status 2.
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from primocap.body.registry import BodyArgs
from primocap.capture.settings import CaptureSettings
from primocap.data.load import load_motion_any
from primocap.data.synth import SynthSettings
from primocap.errors import PrimocapError

Pos = tyro.conf.Positional


def _load_source(path: Path, body_args: BodyArgs, resolution: str, joint_map, units, up, drop_calibration=True):
    """(body, motion): check the file first (a body model can take a minute to build), then load both."""
    if not Path(path).exists():
        raise PrimocapError("file not found", path)
    body = body_args.load_body(resolution)
    return body, load_motion_any(path, body, joint_map, units, up, drop_calibration)


@dataclass
class SynthCmd:
    """Synthesize an untracked point-cloud sequence (and its ground truth) from a motion."""

    motion: Pos[Path]
    """A BVH file (any skeleton the importer maps), an AMASS npz or a primocap motion npz."""
    out: Path
    """Output folder: per-frame PLY + timestamps.txt + ground_truth.npz (+ depth/ with --depth-cameras)."""
    settings: Annotated[SynthSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=SynthSettings)
    joint_map: str | None = None
    """Built-in map name (cmu, cmu-daz, bandai, boxing, mixamo) or a JSON map file."""
    units: str = "auto"
    """Length unit of a BVH file: auto, m, cm, mm, inch, cmu."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False
    """Overwrite --out if it exists."""

    def run(self):
        from primocap.data.synth import synthesize, synthesize_depth, write_synth
        from primocap.io.atomic import check_output_path

        check_output_path(self.out, self.force)
        body, motion = _load_source(self.motion, self.body, "full", self.joint_map, self.units, "auto")
        seq, gt = synthesize(motion, body, self.settings)
        depth = synthesize_depth(motion, body, self.settings) if self.settings.depth_cameras else None
        write_synth(self.out, seq, gt, force=self.force, depth=depth)
        print(
            f"wrote {seq.num_frames} frames ({int(seq.lengths.mean())} points/frame on average) and ground truth to {self.out}"
        )
        if depth is not None:
            print(f"wrote depth images from {len(depth[1])} camera(s) to {self.out / 'depth'} (capture input)")


@dataclass
class EvaluateCmd:
    """Score a capture result (or any motion npz) against a ground_truth.npz."""

    result: Pos[Path]
    """A capture result npz (or a ground_truth.npz: its error to itself is 0)."""
    gt: Path
    """ground_truth.npz written by `primocap synth`."""
    json: bool = False
    """Print the metrics as one JSON object."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)

    def run(self):
        from primocap.evaluate.evaluate import evaluate

        out = evaluate(self.result, self.gt, body_args=self.body)
        if self.json:
            print(json.dumps(out))
        else:
            for k, v in out.items():
                print(f"{k:>16}: {v if v is None or isinstance(v, int) else f'{v:.2f}'}")


@dataclass
class EvaluatePriorCmd:
    """Auto-encode held-out motions with the prior: MPJPE (mm) per sequence duration (paper Fig. 4)."""

    motions: list[str] = field(default_factory=lambda: ["test"])
    """BVH files (any mapped skeleton), primocap motion npz files, or a split name of --data (train/val/test)."""
    checkpoint: Path | None = None
    """Motion-prior checkpoint (default: the shipped prior)."""
    data: Path | None = None
    """Motion cache holding the split named in --motions."""
    durations: str = "0.2,0.5,1,2,3,4,5,6,8"
    """Comma-separated window durations in seconds."""
    max_windows: int = 8
    """Windows per motion and duration."""
    fit_steps: int = 0
    """Steps of fitting each window's latent codes to its joints (Adam, the decoder fixed) before
    decoding: what the decoder can hold, beside what the encoder finds (0: the encoder's codes,
    the auto-encoding error)."""
    json: bool = False
    plot: Path | None = None
    """Write the MPJPE-vs-duration curve to this PNG."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False
    """Overwrite --plot if it exists."""

    def run(self):
        from primocap.evaluate.prior_eval import evaluate_prior, plot_curve
        from primocap.io.atomic import check_output_path
        from primocap.model.checkpoint import load_prior
        from primocap.model.shipped import shipped_prior_path

        if self.plot:  # refused before the evaluation, not after it
            check_output_path(self.plot, self.force)
        if self.checkpoint is None and self.body.body != "anny":
            raise PrimocapError(f"the shipped prior is on Anny; pass --checkpoint, a prior trained on {self.body.body}")
        body = self.body.load_body("decimated")
        ckpt = self.checkpoint or shipped_prior_path()
        model, meta = load_prior(ckpt, body)
        try:
            durations = [float(x) for x in self.durations.split(",") if x.strip()]
        except ValueError:
            raise PrimocapError(f"--durations must be comma-separated seconds, got {self.durations!r}") from None
        if not durations or min(durations) <= 0:
            raise PrimocapError("--durations must be positive")
        motions = _motions(self.motions, self.data, body)
        res = evaluate_prior(model, meta, motions, body, durations, self.max_windows, self.fit_steps)
        if self.plot:
            plot_curve(res, self.plot, force=self.force)
        if self.json:
            print(json.dumps(res))
        else:
            print("duration_s  mpjpe_mm  local_mm  root_mm  root_deg  windows")
            for d, e, lo, r, rd, n in zip(
                *(res[k] for k in ("durations", "mpjpe_mm", "local_mm", "root_mm", "root_deg", "windows"))
            ):
                print(f"{d:>10.1f}  {e:>8.1f}  {lo:>8.1f}  {r:>7.1f}  {rd:>8.1f}  {n:>7d}")


@dataclass
class CaptureCmd:
    """Capture a body motion from an untracked point-cloud sequence (folder of frames or .npz)."""

    input: Pos[Path]
    """Point-cloud sequence: a folder of per-frame .ply/.xyz/.npy/.obj with timestamps.txt or frames.csv, one .npz,
    or depth images (a folder with camera.json and .png/.npy frames, or one such subfolder per camera)."""
    out: Path
    """Result .npz (timestamps, shape, rotations, poses, trans, latents, Chamfer before/after)."""
    fps: float | None = 30.0
    """Output frame rate."""
    timestamps: Path | None = None
    """Text file of output timestamps (seconds, one per line) instead of --fps."""
    input_fps: float | None = None
    """Frame rate of a folder without an index file (t_i = i / fps)."""
    units: str = "m"
    """Units of the input points: m, cm or mm."""
    crop: bool = True
    """Drop a dominant floor plane and the points far from the person before capture, and say how many
    (a clean cloud of a person is left as it is; --no-crop: keep every point)."""
    up: str = "auto"
    """The input axis that points up: auto (the normal of the floor found in the points, else +z), x, y, z,
    -x, -y or -z. The points are brought upright for the capture and the result is written in the input's frame."""
    checkpoint: Path | None = None
    """Motion-prior checkpoint (default: the shipped prior the shipped encoder maps into)."""
    encoder: Path | None = None
    """Point-cloud encoder checkpoint (default: the shipped one)."""
    meshes: Path | None = None
    """Write per-frame PLY meshes (full resolution) to this folder."""
    glb: Path | None = None
    """Write an animated, skinned glTF binary (.glb) of the capture."""
    json: bool = False
    """Print a JSON summary."""
    settings: Annotated[CaptureSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=CaptureSettings)
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False

    def run(self):
        import numpy as np

        from primocap.capture.capture import output_timestamps, result_arrays
        from primocap.io.atomic import check_output_path, save_npz_atomic
        from primocap.io.pointclouds import read_sequence

        check_output_path(self.out, self.force)
        for extra in (self.meshes, self.glb):
            if extra is not None:
                check_output_path(extra, self.force)
        s = self.settings
        if s.iters < 0 or s.refine_iters < 0:
            raise PrimocapError(f"--iters and --refine-iters must be >= 0, got {s.iters} and {s.refine_iters}")
        # streamed: frames are read from disk window by window, so memory does not grow with the input
        seq = read_sequence(self.input, input_fps=self.input_fps, units=self.units, stream=True)
        from primocap.geometry.scene import SceneCleaner, pool_indices, up_rotation

        cleaner = None
        auto = self.up.lower() == "auto"
        found = None  # the floor, fitted once: in the input's frame when it gives the up direction
        if auto or self.crop:
            found = SceneCleaner.fit([seq.points[i] for i in pool_indices(seq.num_frames, 30)], seed=s.seed).floor
        Q = up_rotation(self.up, found if auto else None)
        if not np.allclose(Q, np.eye(3)):
            seq = seq.mapped(lambda p, i: (p.astype(np.float64) @ Q.T).astype(np.float32))
        floor = None if found is None else found.turned(Q)  # the ground, upright like the points
        if self.crop:  # in the upright frame: "horizontal" extents and the floor below the person
            cleaner = SceneCleaner(floor, seed=s.seed)
            seq = seq.mapped(cleaner)
        t_file = None
        if self.timestamps is not None:
            try:
                t_file = np.loadtxt(self.timestamps, ndmin=1)
            except (OSError, ValueError) as e:
                raise PrimocapError(f"cannot read timestamps ({e})", self.timestamps) from None
        t_out = output_timestamps(seq, self.fps, t_file)
        from primocap.evaluate.models import load_models

        models = load_models(self.checkpoint, self.encoder, body=self.body)
        from primocap.capture.capture import in_input_frame

        body_full = models.body_full
        res = in_input_frame(models.capture(seq, s, t_out, floor=floor), body_full, Q)
        arrays = result_arrays(res, body_full, s, str(self.input), models.licence, self.fps if t_file is None else None)
        arrays["up_rotation"] = Q.astype(np.float32)
        save_npz_atomic(self.out, force=self.force, **arrays)
        if self.meshes is not None or self.glb is not None:
            from primocap.data.export import export_motion
            from primocap.evaluate.evaluate import load_result_motion

            motion = load_result_motion(self.out)
            if self.meshes is not None:
                export_motion(motion, body_full, "ply", self.meshes, force=self.force)
            if self.glb is not None:
                export_motion(motion, body_full, "glb", self.glb, force=self.force)
        summary = {
            "chamfer_mm_init": res.chamfer_mm_init,
            "chamfer_mm": res.chamfer_mm,
            "seconds": res.seconds,
            "frames_in": res.frames_in,
            "frames_out": len(res.timestamps),
        }
        if cleaner is not None:
            r = cleaner.report
            summary.update(
                floor_found=r.floor is not None,
                input_points=r.total,
                dropped_floor_points=r.dropped_floor,
                dropped_far_points=r.dropped_far,
            )
            print(r.summary(), file=sys.stderr)
        summary["up_rotation"] = np.round(Q, 6).tolist()
        summary["orientation_margin_min"] = res.orientation_margin_min
        summary["patches"] = [[round(float(x), 4) for x in row] for row in res.patches]  # start, end s, gain
        if self.json:
            print(json.dumps(summary))
        else:
            print(
                f"captured {res.frames_in} input frames -> {len(res.timestamps)} output frames in {res.seconds:.1f} s; "
                f"Chamfer {res.chamfer_mm_init:.1f} mm (encoder) -> {res.chamfer_mm:.1f} mm (optimised); wrote {self.out}"
            )


@dataclass
class BenchmarkCmd:
    """The paper's comparative protocol (Table 1): every method on the same synthesized inputs."""

    out: Path
    """Output folder: results.json, records.jsonl, table.md."""
    motions: list[str] = field(default_factory=lambda: ["test"])
    """BVH / motion npz files, or a split name of --data."""
    data: Path | None = None
    points: str = "100,1000"
    fps: str = "5,10"
    duration: float = 4.0
    max_windows: int = 1
    """4 s windows per motion."""
    max_motions: int | None = None
    """Use at most this many motions, evenly spaced through the list (for quick runs)."""
    methods: str = "primocap,primocap-paper,encoder-only,perframe-slerp,single-code"
    """Comma-separated: primocap, primocap-paper, encoder-only, perframe-slerp, single-code."""
    noise_mm: float = 0.0
    """Gaussian noise on every input point (standard deviation, mm)."""
    views: int = 0
    """Keep the points seen by this many cameras around the subject (0: all)."""
    outliers: float = 0.0
    """Fraction of input points replaced by outliers around the body."""
    floor: bool = False
    """Add floor points under the subject."""
    clutter: int = 0
    """Add this many boxes around the subject."""
    shapes: str = "motion"
    """Body shapes: motion (the one estimated from each motion), random (an adult draw per window),
    or Anny phenotypes in [0, 1] for every window, e.g. weight=0.95,height=0.1,gender=1."""
    crop: bool = False
    """Run capture's scene clean-up (floor, far points) on each input before every method."""
    protocol: Literal["clean", "realistic"] = "clean"
    """realistic: random shapes, 5 mm noise, 2% outliers, 4 views, floor, 3 boxes, clean-up on
    (overrides the options above)."""
    shard: str = "0/1"
    """i/n: run every n-th job starting at i (merge shards with `primocap benchmark merge`)."""
    checkpoint: Path | None = None
    """Motion-prior checkpoint (default: the shipped prior the shipped encoder maps into)."""
    encoder: Path | None = None
    pose_vae: Path | None = None
    """Per-frame pose VAE for perframe-slerp (default: the shipped one)."""
    single_code: Path | None = None
    """m = 1 prior for single-code (default: the shipped one)."""
    settings: Annotated[CaptureSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=CaptureSettings)
    """primocap's capture settings; every optimising method gets iters + refine_iters steps, and the
    seed draws the inputs too."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False

    def run(self):
        from primocap.evaluate.benchmark import benchmark, write_results
        from primocap.evaluate.models import load_models
        from primocap.io.atomic import check_output_path

        check_output_path(self.out, self.force)
        try:
            i, n = (int(x) for x in self.shard.split("/"))
            points = [int(x) for x in self.points.split(",")]
            fps = [float(x) for x in self.fps.split(",")]
        except ValueError:
            raise PrimocapError("--shard is i/n, --points and --fps comma-separated numbers") from None
        if not 0 <= i < n or min(points) < 1 or min(fps) <= 0:
            raise PrimocapError("invalid --shard, --points or --fps")
        methods = [m for m in self.methods.split(",") if m]
        from primocap.evaluate.benchmark import check_methods

        check_methods(methods)
        if self.settings.iters < 0 or self.settings.refine_iters < 0:
            raise PrimocapError("--iters and --refine-iters must be >= 0")
        models = load_models(
            self.checkpoint,
            self.encoder,
            pose_vae=self.pose_vae if "perframe-slerp" in methods else False,
            single_code=self.single_code if "single-code" in methods else False,
            body=self.body,
        )
        body_full = models.body_full
        motions = _motions(self.motions, self.data, body_full)
        if self.max_motions is not None and len(motions) > self.max_motions:
            import numpy as np

            motions = [motions[int(k)] for k in np.linspace(0, len(motions) - 1, self.max_motions).round()]
        from primocap.evaluate.benchmark import REALISTIC

        scene = dict(
            noise_mm=self.noise_mm,
            outliers=self.outliers,
            views=self.views,
            floor=self.floor,
            clutter=self.clutter,
            shapes=self.shapes,
            crop=self.crop,
        )
        if self.protocol == "realistic":
            scene = dict(REALISTIC)
        recs = benchmark(
            motions, models, points, fps, self.duration, methods, self.settings, self.max_windows, (i, n), **scene
        )
        print(write_results(self.out, recs, force=self.force))


@dataclass
class BenchmarkMergeCmd:
    """Join benchmark shards into one results.json and table.md."""

    shards: Pos[list[Path]]
    out: Path
    force: bool = False

    def run(self):
        from primocap.evaluate.benchmark import read_records, write_results
        from primocap.io.atomic import check_output_path

        check_output_path(self.out, self.force)
        recs = [r for d in self.shards for r in read_records(d)]
        print(write_results(self.out, recs, force=self.force))


def _motions(items, data, body):
    motions = []
    for item in items:
        if item in ("train", "val", "test"):
            if data is None:
                raise PrimocapError(f"--motions {item} names a split: pass --data CACHE")
            from primocap.data.prepare import MotionCache

            cache = MotionCache.load(data)
            motions += [cache.motion(c) for c in cache.clip_indices(item)]
        else:
            motions.append(load_motion_any(Path(item), body))
    if not motions:
        raise PrimocapError("no motions given")
    return motions


@dataclass
class DemoCmd:
    """Run the whole pipeline on a shipped sample clip: synthesize, capture, render, view.

    Synthesizes a sparse, partial point-cloud sequence from the clip, captures it, and writes the
    result, meshes, renders, a Chamfer plot and an offline HTML viewer."""

    out: Path = Path("primocap-demo")
    """Output folder."""
    points: int = 300
    fps: float = 10.0
    views: int = 3
    """Virtual cameras (partial clouds); 0 for full clouds."""
    duration: float = 4.0
    settings: Annotated[CaptureSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=CaptureSettings)
    """The capture's settings (the seed also draws the input)."""
    force: bool = False

    def run(self):
        from primocap.demo import run_demo

        run_demo(self.out, self.points, self.fps, self.views, self.duration, self.settings, self.force)


def _result_vertices(path: Path, body_args: BodyArgs):
    """(motion, decimated body, (T, V, 3) vertices) of a result file, for display."""
    import torch

    from primocap.evaluate.evaluate import body_for_id, load_result_motion

    m = load_result_motion(path)
    body = body_for_id(m.body_id, "decimated", body_args)
    R, T, sh = m.torch()
    with torch.no_grad():
        V = body(sh[None], R, T).vertices.numpy()
    return m, body, V


@dataclass
class ViewCmd:
    """View a capture result in the browser: a live viser viewer, or with --html an offline page."""

    result: Pos[Path]
    points: Path | None = None
    """The input point-cloud sequence, shown over the body."""
    html: Path | None = None
    """Write a self-contained offline HTML page here instead of serving the live viewer."""
    host: str = "127.0.0.1"
    """Live viewer: interface to serve on (0.0.0.0 to reach it from other machines)."""
    port: int = 8080
    """Live viewer: port (open http://HOST:PORT)."""
    fps: float = 30.0
    """Initial playback rate (adjustable in the viewer)."""
    max_seconds: float | None = None
    """Live viewer: stop after this many seconds (default: until Ctrl-C)."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False

    def run(self):
        from primocap.io.atomic import check_output_path
        from primocap.io.pointclouds import read_sequence

        if self.html is not None:
            check_output_path(self.html, self.force)
        if not 0 < self.port < 65536:
            raise PrimocapError(f"--port must be in 1..65535, got {self.port}")
        if self.fps <= 0:
            raise PrimocapError(f"--fps must be positive, got {self.fps}")
        m, body, V = _result_vertices(self.result, self.body)
        seq = read_sequence(self.points) if self.points else None
        if self.html is not None:
            from primocap.viz.html import write_viewer

            write_viewer(
                self.html,
                m.timestamps,
                V,
                body.faces().numpy(),
                seq.points if seq else None,
                seq.timestamps if seq else None,
                title=str(self.result.name),
                force=self.force,
            )
            print(f"wrote {self.html}")
            return
        from primocap.viz.live import LiveViewer

        viewer = LiveViewer(
            m.timestamps,
            V,
            body.faces().numpy(),
            seq.points if seq else None,
            seq.timestamps if seq else None,
            host=self.host,
            port=self.port,
            fps=self.fps,
            title=str(self.result.name),
        )
        print(
            f"viewer at http://{'localhost' if self.host in ('127.0.0.1', '0.0.0.0') else self.host}:{viewer.port} (Ctrl-C to stop)",
            flush=True,
        )
        viewer.serve(self.max_seconds)


@dataclass
class RenderCmd:
    """Render a capture result headless to PNG frames and an MP4 or GIF (no display, no GPU)."""

    result: Pos[Path]
    out: Path
    """Output .mp4 (needs imageio-ffmpeg) or .gif; the PNG frames go to a folder beside it."""
    points: Path | None = None
    fps: float = 30.0
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False

    def run(self):
        from primocap.io.atomic import check_output_path
        from primocap.io.pointclouds import read_sequence
        from primocap.viz.render import render_frames, write_video

        check_output_path(self.out, self.force)
        if self.out.suffix.lower() not in (".mp4", ".gif"):
            raise PrimocapError("--out must end in .mp4 or .gif", self.out)
        if self.fps <= 0:
            raise PrimocapError(f"--fps must be positive, got {self.fps}")
        m, body, V = _result_vertices(self.result, self.body)
        pts = None
        if self.points:
            seq = read_sequence(self.points)
            from primocap.viz.live import points_for_frames

            pts = [
                None if k is None else seq.points[k]
                for k in points_for_frames(m.timestamps, seq.timestamps, seq.points)
            ]
        frames_dir = self.out.with_suffix("")
        frames = render_frames(V, body.faces().numpy(), pts, frames_dir.parent / (frames_dir.name + "_frames"))
        write_video(frames, self.out, self.fps, force=self.force)
        print(f"wrote {self.out} ({len(frames)} frames)")


@dataclass
class ExportCmd:
    """Export a capture result (or any motion npz on the body) to glb, bvh, npz-amass or ply."""

    result: Pos[Path]
    out: Path
    """Output file (a folder for ply)."""
    format: Literal["glb", "bvh", "npz-amass", "ply"] = "glb"
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False

    def run(self):
        from primocap.data.export import export_motion
        from primocap.evaluate.evaluate import body_for_id, load_result_motion

        m = load_result_motion(self.result)
        export_motion(m, body_for_id(m.body_id, "full", self.body), self.format, self.out, force=self.force)
        print(f"wrote {self.out}")


@dataclass
class DataPrepareCmd:
    """Import a motion corpus (BVH, folders, .tar.xz, AMASS npz) into a training cache on one body (--body).

    BVH files, folders and .tar.xz archives are retargeted; AMASS npz files are transferred from
    the body named by --source-body."""

    sources: Pos[list[Path]]
    out: Path
    """Cache folder to write."""
    source_body: Literal["smpl", "smplh", "smplx"] | None = None
    """Body model the AMASS .npz sources were fitted with (their motion is transferred onto --body)."""
    source_body_path: Path | None = None
    """Model file of --source-body (.npz preferred)."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    workers: int = 2
    limit: int | None = None
    """Import only the first N files (for quick tests)."""
    force: bool = False

    def run(self):
        from primocap.data.prepare import MotionCache, prepare_cache

        t = time.time()
        if (self.source_body is None) != (self.source_body_path is None):
            raise PrimocapError(
                "--source-body and --source-body-path go together (the SMPL-family model of the AMASS files)"
            )
        src = None if self.source_body is None else (self.source_body, self.source_body_path)
        prepare_cache(
            self.sources,
            self.out,
            body=self.body.body,
            body_path=self.body.body_path,
            workers=self.workers,
            force=self.force,
            limit=self.limit,
            source_body=src,
        )
        c = MotionCache.load(self.out)
        splits = {}
        for clip in c.clips:
            splits[clip["split"]] = splits.get(clip["split"], 0) + 1
        print(
            f"cache {self.out}: {len(c.clips)} clips, {len(c.trans)} frames, splits {splits}, {time.time() - t:.0f} s"
        )


@dataclass
class DataImportCmd:
    """Import one motion file (BVH of any mapped skeleton, AMASS npz) onto the body model."""

    motion: Pos[Path]
    out: Path
    """Motion npz to write."""
    joint_map: str | None = None
    """Built-in map name or a JSON map file (default: choose, or match automatically)."""
    units: str = "auto"
    up: str = "auto"
    """Up axis of the BVH file, e.g. +Y (default: detected)."""
    keep_calibration: bool = False
    """Keep a BVH's leading calibration frames (the skeleton's rest pose, written before the
    motion by some exporters; left out by default, everywhere a BVH is read)."""
    body: Annotated[BodyArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=BodyArgs)
    force: bool = False

    def run(self):
        from primocap.io.atomic import check_output_path

        check_output_path(self.out, self.force)
        with warnings.catch_warnings():  # said once, below, with the option that keeps them
            warnings.filterwarnings("ignore", message=".*the skeleton's calibration pose")
            body, m = _load_source(
                self.motion, self.body, "decimated", self.joint_map, self.units, self.up, not self.keep_calibration
            )
        rep = m.meta.get("retarget")
        if rep is not None:
            print(
                f"joint map: {rep.map_name}; units: {rep.units}; up: {rep.up_axis}; estimated height {rep.height_m:.2f} m"
            )
            for line in rep.log:
                print("  matched", line)
            if rep.calibration_frames:
                print(
                    f"left out the first {rep.calibration_frames} frame(s): the skeleton's calibration pose"
                    " (--keep-calibration keeps them)"
                )
        m.save(self.out, force=self.force)
        print(f"wrote {m.num_frames} frames ({m.duration:.2f} s) to {self.out}")


def _train_prior_cmd():
    from primocap.train.prior import TrainPriorConfig

    return TrainPriorConfig


def _train_mapping_cmd():
    from primocap.train.mapping import TrainMappingConfig

    return TrainMappingConfig


COMMANDS = {
    "synth": SynthCmd,
    "evaluate": EvaluateCmd,
    "evaluate prior": EvaluatePriorCmd,
    "capture": CaptureCmd,
    "benchmark": BenchmarkCmd,
    "demo": DemoCmd,
    "export": ExportCmd,
    "view": ViewCmd,
    "render": RenderCmd,
    "benchmark merge": BenchmarkMergeCmd,
    "data prepare": DataPrepareCmd,
    "data import": DataImportCmd,
    "train prior": _train_prior_cmd,
    "train mapping": _train_mapping_cmd,
}
LAZY = {"train prior", "train mapping"}


def summary(cls) -> str:
    """The first paragraph of a command's docstring, on one line."""
    return " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split())


def _usage() -> str:
    lines = ["usage: primocap COMMAND [--help]", "", "commands:"]
    for name, cls in COMMANDS.items():
        cls = cls() if name in LAZY else cls
        lines.append(f"  {name:<16} {summary(cls)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name = None
    for k in sorted(COMMANDS, key=len, reverse=True):
        words = k.split()
        if argv[: len(words)] == words:
            name, rest = k, argv[len(words) :]
            break
    if name is None:
        print(f"primocap: unknown command {' '.join(argv[:2])!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        cls = COMMANDS[name]() if name in LAZY else COMMANDS[name]
        cfg = tyro.cli(cls, args=rest, prog=f"primocap {name}")
        cfg.run()
    except PrimocapError as e:
        if debug:
            raise
        print(f"primocap {name}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, permissions...: one line, not a traceback
        if debug:
            raise
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"primocap {name}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"primocap {name}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

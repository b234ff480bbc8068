"""``primocap demo``: the whole pipeline on the shipped sample clip (synthesize, capture, score,
render, view), written to one folder."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from primocap.capture.capture import CaptureSettings, output_timestamps, result_arrays
from primocap.data.export import export_motion
from primocap.data.load import load_motion_any
from primocap.data.motion import interpolate_pose
from primocap.data.synth import SynthSettings, synthesize, write_synth
from primocap.errors import PrimocapError
from primocap.evaluate.evaluate import evaluate, load_result_motion
from primocap.evaluate.metrics import chamfer_mm
from primocap.evaluate.models import load_models
from primocap.io.atomic import atomic_path, check_output_path, save_npz_atomic
from primocap.model.shipped import ASSETS
from primocap.viz.html import write_viewer
from primocap.viz.live import points_for_frames
from primocap.viz.render import plot_per_frame, render_frames, write_gif, write_mp4

SAMPLE_CLIP = "01_03.bvh"
"""The shipped sample clip the demo captures (``primocap/assets/samples``)."""


def run_demo(out: Path, points: int, fps: float, views: int, duration: float, settings: CaptureSettings, force: bool):
    """Synthesize ``points`` per frame at ``fps`` from the sample clip (seen by ``views`` virtual
    cameras, 0: full clouds; the first ``duration`` seconds), capture it with the shipped models and
    write the input, result (npz, glb, meshes), a per-frame Chamfer plot, renders and an offline
    viewer to ``out``; print what was written and the errors against the ground truth."""
    check_output_path(out, force)
    clip = ASSETS / "samples" / SAMPLE_CLIP

    models = load_models()
    body, body_full = models.body, models.body_full
    print(f"1/4 synthesizing {points} points/frame at {fps:g} fps from {clip.name} ({views} views)")
    motion = load_motion_any(clip, body_full)
    seq, gt = synthesize(
        motion,
        body_full,
        SynthSettings(points, fps, 0.0, duration, views=views, seed=settings.seed),
    )
    with atomic_path(out, force=force) as root:
        root.mkdir()
        write_synth(root / "input", seq, gt)
        print(f"2/4 capturing {seq.num_frames} frames")
        s = settings
        t_out = output_timestamps(seq, 30.0, None)
        res = models.capture(seq, s, t_out)
        init = models.capture(seq, replace(s, iters=0, refine_iters=0), seq.timestamps, progress=False)

        save_npz_atomic(root / "result.npz", **result_arrays(res, body_full, s, str(clip), models.licence, 30.0))

        captured = load_result_motion(root / "result.npz")
        export_motion(captured, body_full, "glb", root / "result.glb")
        export_motion(captured, body_full, "ply", root / "meshes")
        print("3/4 scoring and plotting")
        metrics = evaluate(root / "result.npz", root / "input" / "ground_truth.npz", body=body_full)
        fin = res.rotations, res.trans

        def per_frame(rot, tr, times):

            R, T = interpolate_pose(res.timestamps, rot, tr, times) if len(rot) != len(times) else (rot, tr)
            with torch.no_grad():
                V = body_full(torch.as_tensor(res.shape)[None], torch.as_tensor(R), torch.as_tensor(T)).vertices
            return chamfer_mm([torch.as_tensor(p) for p in seq.points], V, per_frame=True)

        before = per_frame(init.rotations, init.trans, seq.timestamps)
        after = per_frame(*fin, seq.timestamps)
        plot_per_frame(seq.timestamps, before, after, root / "chamfer.png")
        print("4/4 rendering")
        with torch.no_grad():
            Vd = body(
                torch.as_tensor(res.shape)[None], torch.as_tensor(res.rotations), torch.as_tensor(res.trans)
            ).vertices.numpy()
        pts = [
            None if k is None else seq.points[k] for k in points_for_frames(res.timestamps, seq.timestamps, seq.points)
        ]
        frames = render_frames(Vd, body.faces().numpy(), pts, root / "render")
        write_gif(frames, root / "render.gif", fps=30)
        try:
            write_mp4(frames, root / "render.mp4", fps=30)
            video = "render.mp4 / render.gif"
        except PrimocapError:  # imageio-ffmpeg not installed: the GIF is enough
            video = "render.gif (pip install 'primocap[video]' for an MP4)"
        write_viewer(
            root / "viewer.html",
            res.timestamps,
            Vd,
            body.faces().numpy(),
            seq.points,
            seq.timestamps,
            title="primocap demo",
        )
    print(f"""
wrote {out}/
  input/            the synthesized input (per-frame PLY + timestamps.txt) and ground_truth.npz
  result.npz        the capture: shape, rotations, AMASS-style poses, trans at 30 fps, latents
  result.glb        animated, skinned glTF (Blender: File > Import > glTF; or drag into a browser viewer)
  meshes/           per-frame PLY meshes of the captured body (full resolution)
  chamfer.png       per-input-frame Chamfer, encoder initialisation vs after optimisation
  render/ {video}  input points (left) and the captured body with the points over it (right)
  viewer.html       offline viewer: timeline, play/pause, drag to orbit
numbers (mm): Chamfer to the input clouds {res.chamfer_mm_init:.1f} (encoder) -> {res.chamfer_mm:.1f} (optimised);
  against the ground-truth body at 30 fps: Chamfer {metrics["chamfer_mm"]:.1f}, per-vertex {metrics["vertex_error_mm"]:.1f} (area-weighted {metrics["vertex_error_area_mm"]:.1f}), MPJPE {metrics["mpjpe_mm"]:.1f}
  (Chamfer: mean of the two mean nearest-neighbour distances, not squared; see README)""")

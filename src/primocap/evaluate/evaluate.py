"""Score a result (capture result or any motion file) against a ``ground_truth.npz``.

Metrics (definitions in :mod:`primocap.evaluate.metrics`), all in millimetres, at the
ground-truth timestamps (the result is resampled there: SLERP / linear):

- ``chamfer_mm``: Chamfer distance between the result's body surface and the ground-truth
  surface, each represented by ``SURFACE_SAMPLES`` area-uniform samples per frame (the same
  barycentric samples on both meshes when the topology is the same, so a result scored
  against itself gives 0);
- ``vertex_error_mm``: mean per-vertex Euclidean error (same body model only, else null);
- ``vertex_error_area_mm``: the same error weighted by each vertex's surface area, i.e. the mean
  over the body surface (Anny's dense fingers and face would otherwise dominate);
- ``mpjpe_mm``: mean per-joint position error over the joints both bodies share by name;
- ``height_error_mm``: |standing height (rest-pose mesh) of the result's shape - the truth's|
  (same body model only, else null);
- ``root_deg``: mean geodesic angle between the result's and the truth's root orientations, in
  degrees (same body model only, else null): a body fitted back to front reads about 180.
"""

from __future__ import annotations

from pathlib import Path

import torch

from primocap.body.registry import BodyArgs, load_body
from primocap.data.motion import Motion, load_npz
from primocap.errors import PrimocapError
from primocap.evaluate.metrics import area_vertex_error_mm, chamfer_mm, mpjpe_mm, vertex_error_mm
from primocap.geometry.rotations import rotation_angle
from primocap.geometry.sampling import interpolate_barycentric, sample_surface_barycentric

SURFACE_SAMPLES = 10000


def load_ground_truth(path: str | Path) -> dict:
    with load_npz(path) as d:
        need = ["timestamps", "vertices", "joints", "faces", "body_model", "joint_names"]
        missing = [k for k in need if k not in d]
        if missing:
            raise PrimocapError(f"not a ground_truth.npz: missing {', '.join(missing)}", path)
        gt = {k: d[k] for k in d.files if k != "synth_settings"}
    if gt["vertices"].ndim != 3 or gt["vertices"].shape[0] != len(gt["timestamps"]):
        raise PrimocapError(f"vertices {gt['vertices'].shape} do not match {len(gt['timestamps'])} timestamps", path)
    return gt


def load_result_motion(path: str | Path) -> Motion:
    """A capture result or a ground-truth file as a :class:`Motion`."""
    with load_npz(path) as d:
        return Motion.from_npz(d, str(path))


def surface_chamfer_mm(
    pred_v: torch.Tensor,
    gt_v: torch.Tensor,
    pred_faces,
    gt_faces,
    samples: int = SURFACE_SAMPLES,
    seed: int = 0,
    per_frame=False,
):
    """Chamfer (mm) between two mesh sequences (T, V, 3) through area-uniform surface samples."""
    g = torch.Generator().manual_seed(seed)
    gt_faces = torch.as_tensor(gt_faces, dtype=torch.long)
    pred_faces = torch.as_tensor(pred_faces, dtype=torch.long)
    fi, bw = sample_surface_barycentric(gt_v, gt_faces, samples, g)
    gt_s = interpolate_barycentric(gt_v, gt_faces, torch.stack(fi), torch.stack(bw))
    if pred_v.shape[1:] == gt_v.shape[1:] and torch.equal(pred_faces, gt_faces):
        pr_s = interpolate_barycentric(pred_v, pred_faces, torch.stack(fi), torch.stack(bw))
    else:
        fi2, bw2 = sample_surface_barycentric(pred_v, pred_faces, samples, g)
        pr_s = interpolate_barycentric(pred_v, pred_faces, torch.stack(fi2), torch.stack(bw2))
    return chamfer_mm(pr_s, gt_s, per_frame=per_frame)


def evaluate(result_path: str | Path, gt_path: str | Path, body=None, body_args: BodyArgs | None = None) -> dict:
    """Metrics of ``result_path`` against ``gt_path`` (see module doc). ``body``: the result's
    full-resolution body model (default: built from the result's ``body_model`` id, with
    ``body_args`` for an SMPL-family body: :func:`body_for_id`)."""
    from primocap.data.synth import decode_vertices

    gt = load_ground_truth(gt_path)
    res = load_result_motion(result_path)
    if body is None:
        body = body_for_id(res.body_id, "full", body_args)
    if res.joint_names != body.joint_names:
        raise PrimocapError(f"result joints do not match body model {body.body_id}", result_path)
    m = res.interpolate(gt["timestamps"])
    v, j = decode_vertices(body, m)
    same_body = str(gt["body_model"]) == res.body_id
    out = surface_scores(v, m.rotations[:, 0], res.shape, gt, body, same_body)
    gt_names = [str(n) for n in gt["joint_names"]]
    common = [n for n in body.joint_names if n in gt_names]
    if common:
        pi = [body.joint_names.index(n) for n in common]
        gi = [gt_names.index(n) for n in common]
        out["mpjpe_mm"] = mpjpe_mm(j[:, pi], torch.as_tensor(gt["joints"][:, gi]))
    else:
        out["mpjpe_mm"] = None
    out["frames"] = int(len(gt["timestamps"]))
    return out


def surface_scores(v, root_rotations, shape, gt: dict, body, same_body: bool = True) -> dict:
    """The surface metrics of a result's vertices ``v`` (T, V, 3) at the ground truth's timestamps:
    ``chamfer_mm``, and where the result is on the ground truth's body (``same_body``, and the
    same vertex count) ``vertex_error_mm``, ``vertex_error_area_mm``, ``height_error_mm`` (from
    ``shape``) and ``root_deg`` (from ``root_rotations`` (T, 3, 3)); None where they do not apply."""
    gt_v = torch.as_tensor(gt["vertices"], dtype=torch.float32)
    same_body = same_body and v.shape == gt_v.shape
    out = {
        "chamfer_mm": surface_chamfer_mm(v, gt_v, body.faces(), gt["faces"]),
        "vertex_error_mm": vertex_error_mm(v, gt_v) if same_body else None,
        "vertex_error_area_mm": area_vertex_error_mm(v, gt_v, body.faces()) if same_body else None,
        "height_error_mm": None,
        "root_deg": None,
    }
    if same_body and "rotations" in gt:
        angle = rotation_angle(
            torch.as_tensor(root_rotations, dtype=torch.float64),
            torch.as_tensor(gt["rotations"][:, 0], dtype=torch.float64),
        )
        out["root_deg"] = float(torch.rad2deg(angle).mean())
    if same_body and "shape" in gt:
        with torch.no_grad():
            h = body.height(torch.stack([torch.as_tensor(x, dtype=torch.float32) for x in (shape, gt["shape"])]))
        out["height_error_mm"] = float((h[0] - h[1]).abs() * 1000)
    return out


def body_for_id(body_id: str, resolution: str = "full", body: BodyArgs | None = None):
    """The body model a result names (``body_id``): Anny and the synthetic body by their id, an
    SMPL-family body from ``body`` (``--body``, ``--body-path``), which must be the one named."""
    if body is not None and (body.body != "anny" or body.body_path is not None):
        model = body.load_body(resolution)
        if model.body_id != body_id:
            raise PrimocapError(f"the result is on body {body_id!r}, --body gives {model.body_id!r}")
        return model
    if body_id.startswith("anny"):
        return load_body("anny", resolution=resolution)
    if body_id.startswith("synthetic"):
        return load_body("synthetic")
    raise PrimocapError(
        f"the result is on body {body_id!r}: name its model file",
        hint="pass --body smpl|smplh|smplx --body-path FILE",
    )

"""Renders, the offline viewer page, and the benchmark plumbing (with untrained tiny models)."""

import json

import numpy as np
import pytest
import torch

from primocap.capture.capture import CaptureSettings
from primocap.errors import PrimocapError
from primocap.evaluate.benchmark import Models, benchmark, summarise, table_md
from primocap.model.config import Normalisation, preset
from primocap.model.pointnet import PointCloudEncoder
from primocap.model.pose_vae import PoseVAE, PoseVAEConfig
from primocap.model.prior import MotionPrior

NO_FIT = CaptureSettings(iters=0, refine_iters=0)


@pytest.fixture(scope="module")
def motion(anny_full):
    from primocap.data.load import load_motion_any
    from primocap.model.shipped import ASSETS

    return load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_full)


def test_render_and_viewer(anny_decimated, sliding_body, tmp_path):
    from primocap.viz.html import write_viewer
    from primocap.viz.render import render_frames, write_gif

    T = 3
    V = sliding_body(T, 0.3)
    pts = [V[t][::10] for t in range(T)]
    frames = render_frames(V, anny_decimated.faces().numpy(), pts, tmp_path / "frames", size=160)
    assert len(frames) == T and all(f.stat().st_size > 1000 for f in frames)
    from PIL import Image

    a = np.asarray(Image.open(frames[0]).convert("L"), dtype=float)
    b = np.asarray(Image.open(frames[-1]).convert("L"), dtype=float)
    assert (a < 250).mean() > 0.01  # something is drawn
    assert np.abs(a - b).mean() > 0.1  # and it moves
    gif = write_gif(frames, tmp_path / "x.gif", fps=10)
    assert gif.read_bytes()[:3] == b"GIF"
    html = write_viewer(
        tmp_path / "v.html", np.arange(T) / 30, V, anny_decimated.faces().numpy(), pts, np.arange(T) / 30
    )
    text = html.read_text()
    assert (
        "<canvas" in text and '"V": 1229' in text and "fetch(" not in text and "http" not in text.split("<script>")[1]
    )


def test_benchmark_plumbing(anny_decimated, anny_full, motion):
    torch.manual_seed(0)
    cfg = preset("tiny", num_joints=21, shape_dim=6)
    single = MotionPrior(preset("tiny", num_joints=21, shape_dim=6, num_primitives=1)).eval()
    models = Models(
        MotionPrior(cfg).eval(),
        PointCloudEncoder(cfg).eval(),
        Normalisation(),
        PoseVAE(PoseVAEConfig(num_joints=20)).eval(),
        anny_decimated,
        anny_full,
        single,
    )
    methods = ["primocap", "primocap-paper", "encoder-only", "perframe-slerp", "single-code"]
    recs = benchmark(
        [motion],
        models,
        points=[50],
        fps=[5.0],
        duration=1.0,
        methods=methods,
        settings=CaptureSettings(iters=1, refine_iters=1),
        max_windows=1,
        shard=(0, 1),
    )
    assert [r["method"] for r in recs] == methods
    for r in recs:
        assert np.isfinite(r["chamfer_mm"]) and r["chamfer_mm"] > 0 and r["vertex_error_mm"] > 0
    # the front/back margin of the capture-based methods' kept facing, where it was compared
    assert recs[0]["orientation_margin"] >= 0 and "orientation_margin" not in recs[3]
    summ = summarise(recs)
    assert summ["primocap|50|5"]["sequences"] == 1
    md = table_md(summ)
    assert "perframe-slerp" in md and "VPoser+SLERP" in md and "`single-code`: a one-code prior" in md
    with pytest.raises(PrimocapError, match="unknown method"):
        benchmark([motion], models, [50], [5.0], 1.0, ["vibe"], NO_FIT)
    json.dumps(summ)
    # sharding splits the jobs
    assert benchmark([motion], models, [50], [5.0], 1.0, ["encoder-only"], NO_FIT, shard=(1, 2)) == []


def test_benchmark_realistic_inputs(anny_decimated, anny_full, motion, monkeypatch):
    """Random shapes, floor, clutter, outliers and the clean-up reach every record; the floor the
    clean-up finds reaches the capture (for --floor-weight)."""
    from primocap.evaluate.benchmark import REALISTIC

    torch.manual_seed(0)
    cfg = preset("tiny", num_joints=21, shape_dim=6)
    models = Models(
        MotionPrior(cfg).eval(), PointCloudEncoder(cfg).eval(), Normalisation(), None, anny_decimated, anny_full
    )
    floors, real = [], Models.capture

    def spy(self, *args, floor=None, **kw):
        floors.append(floor)
        return real(self, *args, floor=floor, **kw)

    monkeypatch.setattr(Models, "capture", spy)
    recs = benchmark([motion], models, [200], [5.0], 1.0, ["encoder-only"], NO_FIT, **REALISTIC)
    (r,) = recs
    (floor,) = floors
    assert floor is not None and abs(float(np.asarray(floor.normal)[2])) > 0.99
    benchmark([motion], models, [200], [5.0], 1.0, ["encoder-only"], NO_FIT)
    assert floors[1] is None  # no clean-up, no floor
    assert r["dropped_floor"] > 0.3 * r["input_points"] / 1.8 and r["dropped_far"] > 0
    assert np.isfinite(r["height_error_mm"]) and r["height_error_mm"] > 0
    with pytest.raises(PrimocapError, match="unknown phenotype 'thin'"):
        benchmark([motion], models, [50], [5.0], 1.0, ["encoder-only"], NO_FIT, shapes="thin")
    with pytest.raises(PrimocapError, match="weight must be in"):
        benchmark([motion], models, [50], [5.0], 1.0, ["encoder-only"], NO_FIT, shapes="weight=1.5")


def test_benchmark_fixed_shape(anny_decimated, anny_full, motion, monkeypatch):
    """``shapes`` given as phenotypes puts every window on that body: its height is the one asked."""
    import primocap.data.synth as synth
    from primocap.body.anny import PHENOTYPE_LABELS, beta_to_phenotype

    torch.manual_seed(0)
    cfg = preset("tiny", num_joints=21, shape_dim=6)
    models = Models(
        MotionPrior(cfg).eval(), PointCloudEncoder(cfg).eval(), Normalisation(), None, anny_decimated, anny_full
    )
    shapes, real = [], synth.synthesize

    def spy(*args, **kw):
        seq, gt = real(*args, **kw)
        shapes.append(gt["shape"])
        return seq, gt

    monkeypatch.setattr(synth, "synthesize", spy)
    spec = "weight=0.95,height=0.1"
    (r,) = benchmark([motion], models, [100], [5.0], 1.0, ["encoder-only"], NO_FIT, shapes=spec)
    phen = beta_to_phenotype(torch.as_tensor(shapes[0], dtype=torch.float64)).numpy()
    assert phen[PHENOTYPE_LABELS.index("weight")] == pytest.approx(0.95, abs=1e-4)
    assert phen[PHENOTYPE_LABELS.index("height")] == pytest.approx(0.1, abs=1e-4)
    benchmark([motion], models, [100], [5.0], 1.0, ["encoder-only"], NO_FIT)
    assert not np.allclose(shapes[1], shapes[0], atol=1e-3)  # the motion's own shape otherwise
    assert np.isfinite(r["height_error_mm"])


def test_score_root_orientation_error(anny_full):
    """A result equal to the truth scores 0 degrees; its root turned 90 degrees about z, 90."""
    from primocap.data.load import load_motion_any
    from primocap.data.synth import SynthSettings, synthesize
    from primocap.evaluate.benchmark import score
    from primocap.geometry.rotations import rotation_z
    from primocap.model.shipped import ASSETS

    motion = load_motion_any(ASSETS / "samples" / "01_03.bvh", anny_full)
    _, gt = synthesize(motion, anny_full, SynthSettings(points=50, fps=5.0, duration=0.5, seed=0))
    same = {"rotations": gt["rotations"], "trans": gt["trans"], "shape": gt["shape"]}
    assert score(same, gt, anny_full)["root_deg"] == pytest.approx(0.0, abs=0.05)
    R = gt["rotations"].copy()
    R[:, 0] = rotation_z(torch.tensor(np.pi / 2)).numpy() @ R[:, 0]
    turned = score(dict(same, rotations=R), gt, anny_full)
    assert turned["root_deg"] == pytest.approx(90.0, abs=0.05)


def test_method_settings_give_the_paper_its_own_fit():
    """The paper's fit: the whole budget in latent steps, eq. 6's symmetric Chamfer, no refinement
    and no patches; encoder-only: no steps; primocap: the settings as given."""
    from primocap.evaluate.benchmark import method_settings

    base = CaptureSettings()
    paper = method_settings("primocap-paper", base)
    assert paper.iters == base.iters + base.refine_iters and paper.refine_iters == 0
    assert paper.points_weight == 0.5 and paper.patch_ratio == 0 and base.patch_ratio > 0
    assert method_settings("single-code", base) == paper
    only = method_settings("encoder-only", base)
    assert only.iters == 0 and only.refine_iters == 0
    assert method_settings("primocap", base) is base
    with pytest.raises(PrimocapError, match="not a capture-based method"):
        method_settings("perframe-slerp", base)

"""The paper's comparative protocol (Table 1), every method on the same inputs and metric.

For every motion, 4 s windows are cut; for each (points, fps) cell an input sequence is
synthesized (optionally with noise / partial views), every method captures it, the result is
decoded at 30 fps and scored against the ground-truth surface with the project's Chamfer (mm)
and per-vertex error (mm). Work can be split with ``--shard i/n`` and joined with
``primocap benchmark merge``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from primocap.body.metrics import posed_surface
from primocap.capture.capture import CaptureSettings
from primocap.errors import PrimocapError
from primocap.evaluate.models import Models

#: the paper's Table 1 (Chamfer, mm): {method: {(points, fps): value}}
PAPER_TABLE1 = {
    "VPoser+SLERP": {(100, 5): 27, (100, 10): 25, (1000, 5): 24, (1000, 10): 20, (10000, 5): 24, (10000, 10): 20},
    "Xu et al.": {(100, 5): 28, (100, 10): 26, (1000, 5): 26, (1000, 10): 24, (10000, 5): 26, (10000, 10): 24},
    "Li et al.": {(100, 5): 83, (100, 10): 79, (1000, 5): 52, (1000, 10): 48, (10000, 5): 42, (10000, 10): 40},
    "Ours (paper)": {(100, 5): 21, (100, 10): 17, (1000, 5): 17, (1000, 10): 13, (10000, 5): 17, (10000, 10): 13},
}
#: every method gets the same optimisation budget: ``iters + refine_iters`` Adam steps
METHODS = ("primocap", "primocap-paper", "encoder-only", "perframe-slerp", "single-code")
METHOD_NOTES = {
    "primocap": "encoder init, latent fit, then latent + smooth residual fit (the default)",
    "primocap-paper": "encoder init, latent (z, beta) fit only (the paper's eq. 6)",
    "encoder-only": "point-cloud encoder prediction, no optimisation",
    "perframe-slerp": "per-frame pose-VAE fit, SLERP to 30 fps (the paper's VPoser+SLERP)",
    "single-code": "a one-code prior (m = 1), latent fit from z = 0",
}


def check_methods(methods: list[str]) -> None:
    """Refuse an empty list or an unknown method name."""
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise PrimocapError(f"unknown method(s) {', '.join(bad) or '(none given)'}; choose from {', '.join(METHODS)}")


def method_settings(method: str, base: CaptureSettings) -> CaptureSettings:
    """The capture settings of a capture-based method: ``base`` for primocap; the same budget
    (``iters + refine_iters`` latent steps), the symmetric Chamfer of eq. 6 and no patches for the
    paper's fit and single-code; no optimisation for encoder-only."""
    total = base.iters + base.refine_iters
    if method == "primocap":
        return base
    if method in ("primocap-paper", "single-code"):
        return replace(base, iters=total, refine_iters=0, points_weight=0.5, patch_ratio=0.0)
    if method == "encoder-only":
        return replace(base, iters=0, refine_iters=0)
    raise PrimocapError(f"{method!r} is not a capture-based method")


def run_method(method: str, seq, models: Models, t_out: np.ndarray, settings: CaptureSettings, floor=None) -> dict:
    """Run one method with ``settings`` (see :func:`method_settings`; perframe-slerp gets the
    same total budget of Adam steps). ``floor``: the ground plane the scene clean-up found, given
    to the capture-based methods (it weighs in their fit with ``floor_weight`` > 0)."""
    from primocap.capture.perframe import fit_perframe

    if method in ("primocap", "primocap-paper", "encoder-only", "single-code"):
        r = models.capture(
            seq,
            method_settings(method, settings),
            t_out,
            progress=False,
            single_code=method == "single-code",
            floor=floor,
        )
        return {
            "rotations": r.rotations,
            "trans": r.trans,
            "shape": r.shape,
            "seconds": r.seconds,
            "margin": r.orientation_margin_min,
            "patches": r.patches.tolist(),
        }
    if method == "perframe-slerp":
        if models.pose_vae is None:
            raise PrimocapError("perframe-slerp needs a pose VAE (--pose-vae)")
        total = settings.iters + settings.refine_iters
        return fit_perframe(seq, models.pose_vae, models.body, models.body_full, t_out, iters=total, seed=settings.seed)
    raise PrimocapError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


#: the realistic protocol (``primocap benchmark --protocol realistic``): inputs like real sensors give
REALISTIC = dict(noise_mm=5.0, outliers=0.02, views=4, floor=True, clutter=3, shapes="random", crop=True)


def score(result: dict, gt: dict, body_full) -> dict:
    """Surface metrics (:func:`primocap.evaluate.evaluate.surface_scores`) of a capture's
    ``rotations``, ``trans`` and ``shape`` at the ground truth's timestamps."""
    from primocap.evaluate.evaluate import surface_scores

    V, _ = posed_surface(body_full, result["shape"], result["rotations"], result["trans"])
    return surface_scores(V, torch.as_tensor(result["rotations"])[:, 0], result["shape"], gt, body_full)


def benchmark(
    motions: list,
    models: Models,
    points: list[int],
    fps: list[float],
    duration: float,
    methods: list[str],
    settings: CaptureSettings,
    max_windows: int = 1,
    shard: tuple[int, int] = (0, 1),
    noise_mm: float = 0.0,
    views: int = 0,
    outliers: float = 0.0,
    floor: bool = False,
    clutter: int = 0,
    shapes: str = "motion",
    crop: bool = False,
) -> list[dict]:
    """-> one record per (motion window, cell, method).

    ``settings``: primocap's capture settings (the other methods' derive from them, see
    :func:`method_settings`; their seed also draws the inputs); ``shapes``: ``motion`` (the shape
    estimated from each motion), ``random`` (a draw per window) or Anny phenotypes for every
    window, e.g. ``weight=0.95,height=0.1`` (see :attr:`primocap.data.synth.SynthSettings.shape`); ``crop``: run the scene clean-up
    (:func:`primocap.geometry.scene.clean_scene`) on each input before every method."""
    seed = settings.seed
    check_methods(methods)
    from primocap.data.synth import SynthSettings, parse_shape, synthesize

    if shapes != "motion":
        parse_shape(shapes)

    jobs = []
    for mi, m in enumerate(motions):
        starts = np.arange(0, m.duration - duration + 1e-6, duration)[:max_windows]
        for s0 in starts:
            for p in points:
                for f in fps:
                    jobs.append((mi, float(s0), p, f))
    i, n = shard
    jobs = jobs[i::n]
    recs = []
    bar = tqdm(total=len(jobs) * len(methods), desc="benchmark", unit="run", disable=None)
    for mi, s0, p, f in jobs:
        m = motions[mi]
        shape = None if shapes == "motion" else shapes
        # a random shape per motion window (the same for every cell and method)
        shape_seed = seed + 1000 * mi + int(round(s0 * 10)) if shapes == "random" else seed
        st = SynthSettings(
            points=p,
            fps=f,
            start=s0,
            duration=duration,
            noise_mm=noise_mm,
            outliers=outliers,
            views=views,
            floor=floor,
            clutter=clutter,
            shape=shape,
            seed=shape_seed,
        )
        seq, gt = synthesize(m, models.body_full, st)
        extra, found = {}, None
        if crop:
            from primocap.geometry.scene import clean_scene

            pts, rep = clean_scene(list(seq.points), seed=seed)
            seq = type(seq)(pts, seq.timestamps, seq.source, seq.frame_names)
            extra = {"dropped_floor": rep.dropped_floor, "dropped_far": rep.dropped_far, "input_points": rep.total}
            found = rep.floor
        for meth in methods:
            res = run_method(meth, seq, models, gt["timestamps"], settings, floor=found)
            sc = score(res, gt, models.body_full)
            recs.append(
                {
                    "motion": m.source,
                    "start": s0,
                    "points": p,
                    "fps": f,
                    "method": meth,
                    "seconds": res["seconds"],
                    **({} if res.get("margin") is None else {"orientation_margin": res["margin"]}),
                    **({"patches": res["patches"]} if res.get("patches") else {}),
                    **sc,
                    **extra,
                }
            )
            bar.update()
            bar.set_postfix(method=meth, chamfer=f"{sc['chamfer_mm']:.1f}")
    bar.close()
    return recs


RECORD_KEYS = ("method", "points", "fps", "chamfer_mm", "vertex_error_mm", "seconds")


def write_results(out: Path, recs: list[dict], force: bool = False) -> str:
    """Write ``records.jsonl``, ``results.json`` and ``table.md`` into the folder ``out`` atomically; -> the table."""
    from primocap.io.atomic import atomic_path

    summ = summarise(recs)
    table = table_md(summ)
    with atomic_path(out, force=force) as tmp:
        tmp.mkdir()
        (tmp / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
        (tmp / "results.json").write_text(json.dumps(summ, indent=1))
        (tmp / "table.md").write_text(table)
    return table


def read_records(folder: Path) -> list[dict]:
    """The validated records of a benchmark (shard) folder."""
    f = Path(folder) / "records.jsonl"
    if not f.exists():
        raise PrimocapError("not a benchmark folder (no records.jsonl)", folder)
    recs = []
    for i, line in enumerate(f.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except ValueError:
            raise PrimocapError(f"line {i} is not JSON", f) from None
        missing = [k for k in RECORD_KEYS if k not in r]
        if missing:
            raise PrimocapError(f"line {i} lacks {', '.join(missing)}", f)
        recs.append(r)
    return recs


def summarise(recs: list[dict]) -> dict:
    cells = {}
    for r in recs:
        key = f"{r['method']}|{r['points']}|{r['fps']:g}"
        cells.setdefault(key, []).append(r)
    out = {}
    for key, rs in sorted(cells.items()):
        meth, p, f = key.split("|")
        out[key] = {
            "method": meth,
            "points": int(p),
            "fps": float(f),
            "sequences": len(rs),
            "chamfer_mm": float(np.mean([r["chamfer_mm"] for r in rs])),
            "vertex_error_mm": float(np.mean([r["vertex_error_mm"] for r in rs])),
            "vertex_error_area_mm": (
                float(np.mean([r["vertex_error_area_mm"] for r in rs]))
                if all("vertex_error_area_mm" in r for r in rs)
                else None
            ),
            "height_error_mm": (
                float(np.mean([r["height_error_mm"] for r in rs])) if all("height_error_mm" in r for r in rs) else None
            ),
            "root_deg": float(np.mean([r["root_deg"] for r in rs])) if all("root_deg" in r for r in rs) else None,
            "root_deg_worst": float(max(r["root_deg"] for r in rs)) if all("root_deg" in r for r in rs) else None,
            "seconds": float(np.mean([r["seconds"] for r in rs])),
        }
    return out


def table_md(summary: dict, title: str = "") -> str:
    pts = sorted({v["points"] for v in summary.values()})
    fps = sorted({v["fps"] for v in summary.values()})
    cols = [(p, f) for p in pts for f in fps]
    head = "| method | " + " | ".join(f"{p} pts / {f:g} fps" for p, f in cols) + " |"
    lines = [
        f"Chamfer distance (mm, lower is better){': ' + title if title else ''}",
        "",
        head,
        "|---|" + "---:|" * len(cols),
    ]
    methods = sorted({v["method"] for v in summary.values()}, key=lambda m: METHODS.index(m) if m in METHODS else 99)
    for meth in methods:
        row = []
        for p, f in cols:
            v = summary.get(f"{meth}|{p}|{f:g}")
            if not v:
                row.append("–")
            elif v.get("vertex_error_area_mm") is not None:
                row.append(f"{v['chamfer_mm']:.1f} ({v['vertex_error_mm']:.0f} / {v['vertex_error_area_mm']:.0f})")
            else:
                row.append(f"{v['chamfer_mm']:.1f} ({v['vertex_error_mm']:.0f})")
        lines.append(f"| {meth} | " + " | ".join(row) + " |")
    for meth, vals in PAPER_TABLE1.items():
        lines.append(
            f"| *{meth}* (paper, other data) | " + " | ".join(str(vals.get((p, int(f)), "–")) for p, f in cols) + " |"
        )
    lines += [
        "",
        "Ours: Chamfer mm (in brackets: per-vertex error / area-weighted per-vertex error, mm), same inputs and the same number of fitting",
        "iterations for every optimising method (perframe-slerp also gets 4 x 15 to pick its heading). Paper",
        "rows: Table 1 of Marsot et al. 2022 on their multi-view test set, printed for reference only",
        "(different data).",
        "",
    ]
    lines += [f"- `{m}`: {METHOD_NOTES[m]}" for m in methods if m in METHOD_NOTES]
    return "\n".join(lines) + "\n"

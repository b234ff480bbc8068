"""Run-folder state shared by the training loops: an atomic checkpoint and its resume.

``RUN/ckpt/`` holds ``last.safetensors`` (model + metadata), ``optim.pt`` (optimiser state,
loaded with ``weights_only=True``), ``state.json`` (step, best score) and, with ``--ema``,
``average.safetensors`` (the moving average of the weights); the folder is written
as a whole and renamed into place, so a kill at any moment leaves the previous complete
checkpoint or the new one, never a mix. ``RUN/last.safetensors`` and ``RUN/state.json`` are
copies for people and tools.
"""

from __future__ import annotations

import json
import math
import shutil
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch

from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path, write_text_atomic
from primocap.model.checkpoint import read_checkpoint, save_checkpoint
from primocap.runtime import native_bf16


@dataclass(kw_only=True)
class RunConfig:
    """The options every training run has (``train prior``, ``train mapping``): length, learning
    rate schedule, logging, validation and checkpoint intervals, resume, threads, precision."""

    steps: int = 20000
    """Length of the run; the learning rate follows a cosine from --lr to --lr / 10 over it."""
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 200
    """Linear learning-rate warm-up from 0 over this many steps."""
    val_every: int = 500
    ckpt_every: int = 250
    log_every: int = 25
    seed: int = 0
    max_minutes: float | None = None
    """Stop (with a checkpoint) after this much wall time."""
    bf16: bool = field(default_factory=native_bf16)
    """bf16 autocast on CPU; by default on where the CPU has native bf16 (:func:`primocap.runtime.native_bf16`:
    there about 3x faster than float32; elsewhere about 2x slower)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint."""
    force: bool = False
    """Start afresh in an existing --out."""
    threads: int | None = None
    """Torch threads (None: torch's default)."""
    ema: float = 0.0
    """Decay per step of an exponential moving average of the weights (e.g. 0.999: a memory of
    about 1,000 steps), which validation scores and ``best.safetensors`` holds instead of the
    weights of the step (0: off; ``train prior`` also logs the step's own scores, ``step_val_*``).
    Averaging the last steps of a noisy run lands nearer the minimum than any one step."""


RUN_FILES = ("metrics.jsonl", "last.safetensors", "best.safetensors", "optim.pt", "state.json", "ckpt")


def clear_run(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for f in RUN_FILES:
        p = out / f
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)


class WeightAverage:
    """Exponential moving average of a module's floating-point weights and buffers:
    ``avg <- decay * avg + (1 - decay) * w`` after each step (:meth:`update`), starting from the
    weights it is built with; :meth:`applied` puts the average into the module for a while
    (validation, a checkpoint), then the step's weights back."""

    def __init__(self, module: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise PrimocapError(f"--ema is a decay per step in (0, 1), got {decay}")
        self.decay = decay
        self.values = {k: v.detach().clone() for k, v in module.state_dict().items() if v.is_floating_point()}

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        state = module.state_dict()
        for k, avg in self.values.items():
            avg.lerp_(state[k].detach().to(avg.dtype), 1.0 - self.decay)

    @contextmanager
    def applied(self, module: torch.nn.Module):
        step_weights = {k: v.detach().clone() for k, v in module.state_dict().items() if k in self.values}
        module.load_state_dict(self.values, strict=False)
        try:
            yield module
        finally:
            module.load_state_dict(step_weights, strict=False)


@contextmanager
def averaged(module: torch.nn.Module, average: WeightAverage | None):
    """``module`` with ``average`` applied (as it is without one)."""
    if average is None:
        yield module
    else:
        with average.applied(module):
            yield module


def save_run_state(
    out: Path, module, meta: dict, opt, step: int, best: float, average: WeightAverage | None = None
) -> None:
    state = {"step": step, "best": None if not math.isfinite(best) else best}
    with atomic_path(out / "ckpt") as tmp:
        tmp.mkdir()
        save_checkpoint(tmp / "last.safetensors", module, meta)
        torch.save(opt.state_dict(), tmp / "optim.pt")
        if average is not None:
            with average.applied(module):
                save_checkpoint(tmp / "average.safetensors", module, meta)
        (tmp / "state.json").write_text(json.dumps(state))
    for name in ("last.safetensors", "state.json"):
        with atomic_path(out / name) as tmp:
            shutil.copyfile(out / "ckpt" / name, tmp)


def load_run_state(out: Path, module, opt, average: WeightAverage | None = None) -> tuple[int, float, dict]:
    """Restore module, optimiser and ``average`` (from the step's weights when the run had none)
    from ``RUN/ckpt``; -> (step, best, checkpoint metadata)."""
    ck = out / "ckpt"
    if not (ck / "state.json").exists():
        raise PrimocapError("no complete checkpoint to resume from (RUN/ckpt/state.json is missing)", out)
    meta, weights = read_checkpoint(ck / "last.safetensors")
    try:
        st = json.loads((ck / "state.json").read_text())
        opt_state = torch.load(ck / "optim.pt", weights_only=True)
    except (OSError, ValueError, RuntimeError) as e:
        raise PrimocapError(f"corrupt checkpoint ({e})", ck) from None
    if meta.get("step") != st.get("step"):
        raise PrimocapError(f"checkpoint weights are at step {meta.get('step')} but its state at {st.get('step')}", ck)
    try:
        module.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise PrimocapError(f"checkpoint does not match the model ({str(e).splitlines()[0]})", ck) from None
    opt.load_state_dict(opt_state)
    if average is not None:
        saved = read_checkpoint(ck / "average.safetensors")[1] if (ck / "average.safetensors").exists() else weights
        for k, avg in average.values.items():
            avg.copy_(saved[k])
    best = st["best"] if st.get("best") is not None else float("inf")
    return int(st["step"]), best, meta


def lr_at(step: int, cfg) -> float:
    """Learning rate at ``step``: linear warm-up over ``cfg.warmup_steps``, then a cosine from
    ``cfg.lr`` to ``cfg.lr / 10`` at ``cfg.steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def truncate_metrics(path: Path, step: int) -> None:
    """Drop logged lines past ``step`` (written after the last checkpoint of a killed run)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by a kill
    write_text_atomic(path, "".join(line + "\n" for line in keep))


def jsonable(d):
    """``d`` with everything JSON cannot hold (paths, ...) as strings."""
    return json.loads(json.dumps(d, default=str))


def plot_metrics(metrics_path: Path, png: Path) -> None:
    """Loss curves (log scale) to a PNG; silently skipped if matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    if not metrics_path.exists():
        return
    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    if not rows:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for k in ("total", "rec_pose", "segment", "vertex", "rec_trans"):
        pts = [(r["step"], r[k]) for r in rows if k in r]
        if pts:
            axes[0].plot(*zip(*pts), label=k)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].legend()
    pts = [(r["step"], r["val_mpjpe_mm"]) for r in rows if "val_mpjpe_mm" in r]
    if pts:
        axes[1].plot(*zip(*pts), "o-")
    axes[1].set_title("validation MPJPE (mm)")
    axes[1].set_xlabel("step")
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)

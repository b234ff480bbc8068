"""Stage 1: train the motion prior on a prepared motion cache.

``primocap train prior --data CACHE --preset cpu --out RUN``. The run folder holds
``ckpt/`` (the last checkpoint, written atomically as a folder: see
:mod:`primocap.train.runstate`), ``last.safetensors`` / ``best.safetensors`` (self-describing
checkpoints), ``state.json``, ``metrics.jsonl`` (one
line per logged step, no gaps or duplicates across resumes) and ``loss.png``. The data order is
a function of (seed, step), so ``--resume`` continues exactly where the last checkpoint was.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from primocap.body.metrics import full_rotations, motion_errors
from primocap.body.registry import BodyArgs
from primocap.errors import PrimocapError
from primocap.io.atomic import write_text_atomic
from primocap.model.checkpoint import (
    deepen_encoder,
    prior_meta,
    read_checkpoint,
    regain_height,
    save_checkpoint,
    widen_mlp,
)
from primocap.model.config import (
    DECODING_FIELDS,
    GROWABLE_FIELDS,
    RESCALABLE_FIELDS,
    TRAINING_FIELDS,
    Normalisation,
    PriorConfig,
    preset,
    with_defaults,
)
from primocap.model.prior import MotionPrior
from primocap.runtime import denormals_flushed, native_bf16
from primocap.train.data import Batch, WindowSampler, motion_augmentations
from primocap.train.losses import LossWeights, decoded_float, joint_loss, prior_losses
from primocap.train.runstate import (
    RunConfig,
    WeightAverage,
    averaged,
    clear_run,
    jsonable,
    load_run_state,
    lr_at,
    plot_metrics,
    save_run_state,
    truncate_metrics,
)


@dataclass(kw_only=True)
class TrainPriorConfig(RunConfig, BodyArgs):
    """Train the motion prior (stage 1) on a motion cache, with checkpoints, validation and resume."""

    data: Path
    """Motion cache written by `primocap data prepare`."""
    out: Path
    """Run folder (checkpoints, metrics.jsonl, loss.png)."""
    preset: str = "cpu"
    """Model preset: paper, cpu, cpu-m16, tiny, ablation-m1, ablation-m4, ablation-m4-fixed."""
    dropout: float | None = None
    """Dropout of the prior's layers (None: the preset's). The weights do not depend on it, so a
    run started with --init may change it (a regulariser for a warm restart)."""
    primitive_hidden: int | None = None
    """Hidden width of the primitive MLP (None: the preset's). With --init from a narrower prior
    the MLP is grown: its units kept, the new ones entering with zero outgoing weights, so the
    run starts from the checkpoint's function with more capacity."""
    motion_encoder_layers: int | None = None
    """Transformer layers of the prior's motion encoder (None: the preset's).
    With --init from a shallower prior the new layers come after the
    checkpoint's, each starting as the identity."""
    height_gain: float | None = None
    """Gain on the root height the motion encoder reads (None: the preset's,
    1). With --init from another gain, the encoder's first layer is rescaled
    so the run starts from the checkpoint's function."""
    frames: int = 64
    """n: frames drawn per training window (the paper uses 100)."""
    weight_decay: float = 0.0
    vertex_frames: int = 0
    """Frames per batch on which the per-vertex loss is computed (0: no vertex loss; the joint
    loss on every frame carries the 3D term)."""
    canonical_heading: bool = True
    """Turn each window to a zero mean heading (carried outside the latent, like its centre);
    off: a random yaw per window, learned by the latent."""
    height_ref: float | None = 0.85
    """Move each window up or down so that its mean root height is this many metres (carried
    outside the latent, like its centre: clips whose root sits higher or lower than the training
    data's, or a crouch, are then in range; 0.85 is the mean of Bandai Namco's retargeted to
    Anny). None: absolute heights, as priors trained before this option."""
    still: float = 0.0
    """Probability that a training window is its first frame held still (a person standing still)."""
    tpose: float = 0.0
    """Probability that a training window opens in a T-pose, the arms turning into the motion's
    at a random time (or never): clips from other mocap sources start so
    (:class:`~primocap.train.data.WindowSampler`)."""
    reverse: float = 0.0
    """Probability that a training window plays backwards in time (the same poses, the last
    first: a person walking backwards, sitting down played as standing up)."""
    mix_upper: float = 0.0
    """Probability that a training window takes its upper body's joint rotations (the spine up,
    arms and head) from another window of the batch (:class:`~primocap.train.data.WindowSampler`)."""
    mix_limbs: float = 0.0
    """Probability that a training window takes each limb (legs, arms, neck and head:
    :func:`~primocap.train.data.limb_parts`), with even odds, from its own other window of the batch."""
    balance: float = 0.75
    """Content balancing: each group of training clips (``DATASET_CONTENT`` of Bandai Namco-style
    names, else the clip's folder) is drawn in proportion to its frames to the power 1 - this
    (0: every frame equally likely; 1: every group equally often)."""
    jitter_deg: float = 0.0
    """Joint-offset augmentation: each training window turns every joint but the root by a constant
    random rotation, per axis normal with a standard deviation drawn uniformly in [0, this] degrees."""
    window_s: tuple[float, float] | None = None
    """Duration range of the training windows, seconds, drawn uniformly before the speed
    augmentation and stored in the checkpoint's normalisation (None: :class:`Normalisation`'s).
    Validation keeps Normalisation's range, so that runs compare."""
    speed: tuple[float, float] = (0.7, 1.6)
    """Time-scaling augmentation: each training window plays its clip at a speed drawn
    log-uniformly in this range."""
    bounce: tuple[float, float] = (1.0, 1.0)
    """Vertical augmentation: each training window's root height varies about
    its mean by a factor drawn log-uniformly in this range (a bouncier or
    flatter gait, a deeper crouch; the joint angles are kept, so the feet may
    leave or enter the floor). (1, 1): off."""
    grad_share_every: int = 250
    """Every this many steps, log each loss term's share of the gradient norm (0: never)."""
    val_batches: int = 4
    init: Path | None = None
    """Start from this prior checkpoint's weights (fine-tuning; its config must match --preset)."""
    grad_clip: float = 1.0
    """Gradient-norm clipping threshold."""
    weights: LossWeights = field(default_factory=LossWeights)

    def run(self):
        train_prior(self)


def vertex_loss(body, dec, batch: Batch, modelled, norm: Normalisation, k: int, gen: torch.Generator):
    """Mean squared per-vertex error (m^2) on k random frames of the batch."""
    B, n = batch.t.shape
    idx = torch.randperm(B * n, generator=gen)[:k]
    bi = idx // n

    def verts(p6, tr):
        R = full_rotations(p6.reshape(B * n, *p6.shape[2:])[idx].float(), modelled, body.num_joints)
        T = tr.reshape(B * n, 3)[idx].float() * norm.trans_scale + batch.center[bi]
        return body(batch.beta[bi], R, T).vertices

    with torch.no_grad():
        gt = verts(batch.pose6d, batch.trans)
    pr = verts(dec.pose6d, dec.trans)
    return (pr - gt).pow(2).sum(-1).mean()


def training_shape(cache) -> torch.Tensor | None:
    """The one body shape of the cache's training clips (S,), or None when they have several
    (within 1e-6): a prior trained on one shape decodes with it whatever shape it is given
    (``ImplicitDecoder.fixed_shape``)."""
    shapes = np.array([cache.shapes[c] for c in cache.clip_indices("train")], dtype=np.float64)
    if len(shapes) == 0 or np.abs(shapes - shapes[0]).max() > 1e-6:
        return None
    return torch.tensor(shapes[0], dtype=torch.float32)


def init_weights(
    model: torch.nn.Module, path: Path, config: dict, body, expect: dict | None = None, what: str = "checkpoint"
) -> None:
    """Load a checkpoint's weights into ``model`` strictly (same architecture and body model).

    A prior's sizes in ``GROWABLE_FIELDS`` may be larger in ``config`` than in the checkpoint:
    the checkpoint's primitive MLP is then widened (:func:`widen_mlp`) and its motion encoder
    deepened (:func:`deepen_encoder`) into the model's, starting from the same function; its
    ``height_gain`` may differ either way (the encoder's first layer rescaled: :func:`regain_height`);
    for a point-cloud encoder (which has none of them) they may differ either way.
    ``expect``: further metadata entries the checkpoint must hold (else "--init is not a WHAT")."""
    meta, state = read_checkpoint(path)
    if any(meta.get(k) != v for k, v in (expect or {}).items()):
        raise PrimocapError(f"--init is not a {what}", path)
    old = with_defaults(meta.get("config") or {})
    grow = meta.get("kind") == "motion-prior" and isinstance(model, MotionPrior)

    def weights_of(c):  # the growable sizes are the prior's own: an encoder's weights never hold them
        free = DECODING_FIELDS + TRAINING_FIELDS + GROWABLE_FIELDS + RESCALABLE_FIELDS
        return {k: v for k, v in c.items() if k not in free}

    if weights_of(old) != weights_of(config):
        raise PrimocapError("--init checkpoint has another model config than this run (check --preset)", path)
    if grow:
        was, now = PriorConfig(**old), PriorConfig(**config)
        sizes = {"primitive_hidden": "primitive_hidden", "motion_encoder_layers": "motion_layers"}
        for k, attr in sizes.items():
            a, b = getattr(was, attr), getattr(now, attr)
            if not isinstance(a, int) or a > b:
                raise PrimocapError(f"--init checkpoint's {k} is {a}: this run's {b} may grow it, not shrink it", path)
        if was.primitive_hidden != now.primitive_hidden:
            state = widen_mlp(state, model, "decoder.primitive.")
        if was.motion_layers != now.motion_layers:
            state = deepen_encoder(state, model, "encoder.seq.encoder.layers.")
        if was.height_gain != now.height_gain:
            state = regain_height(state, was.height_gain, now.height_gain)
    if meta.get("body_model") != body.body_id:
        raise PrimocapError(f"--init checkpoint is for body {meta.get('body_model')}, not {body.body_id}", path)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise PrimocapError(f"--init weights do not fit the model: {str(e).splitlines()[0]}", path) from None


def train_prior(cfg: TrainPriorConfig) -> Path:
    """Run ``cfg``'s training (denormals flushed while it runs) -> its run folder."""
    with denormals_flushed():
        return _train_prior(cfg)


def _train_prior(cfg: TrainPriorConfig) -> Path:
    from primocap.data.prepare import MotionCache

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if cfg.steps < 1 or cfg.batch_size < 1 or cfg.frames < 2:
        raise PrimocapError("--steps and --batch-size must be >= 1 and --frames >= 2")
    for name in ("still", "tpose", "reverse", "mix_upper", "mix_limbs", "balance"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise PrimocapError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(cfg, name)}")
    if not 0.0 < cfg.bounce[0] <= cfg.bounce[1]:
        raise PrimocapError(f"--bounce must be two factors 0 < LO <= HI, got {cfg.bounce}")
    if cfg.dropout is not None and not 0.0 <= cfg.dropout < 1.0:
        raise PrimocapError(f"--dropout must lie in [0, 1), got {cfg.dropout}")
    if cfg.primitive_hidden is not None and cfg.primitive_hidden < 1:
        raise PrimocapError(f"--primitive-hidden must be >= 1, got {cfg.primitive_hidden}")
    if cfg.motion_encoder_layers is not None and cfg.motion_encoder_layers < 1:
        raise PrimocapError(f"--motion-encoder-layers must be >= 1, got {cfg.motion_encoder_layers}")
    if cfg.height_gain is not None and not cfg.height_gain > 0:
        raise PrimocapError(f"--height-gain must be > 0, got {cfg.height_gain}")
    val_norm = Normalisation(frames=cfg.frames, canonical_heading=cfg.canonical_heading, height_ref=cfg.height_ref)
    norm = val_norm.with_windows(cfg.window_s)
    if not 0.0 <= cfg.jitter_deg <= 90.0:
        raise PrimocapError(f"--jitter-deg is an angle in [0, 90] degrees, got {cfg.jitter_deg}")
    from primocap.train import distributed as D

    info = D.setup_distributed()
    if out.exists() and not (cfg.resume or cfg.force):
        raise PrimocapError("run folder exists; pass --resume to continue it or --force to start afresh", out)
    D.barrier(info)  # every rank has checked before rank 0 creates the folder
    cache = MotionCache.load(cfg.data)
    body = cfg.load_body("decimated")
    if cache.meta["body_model"] != body.body_id:
        raise PrimocapError(f"cache is for body {cache.meta['body_model']}, training uses {body.body_id}", cfg.data)
    modelled = body.modelled_indices
    sizes = {
        k: v
        for k, v in (
            ("dropout", cfg.dropout),
            ("primitive_hidden", cfg.primitive_hidden),
            ("motion_encoder_layers", cfg.motion_encoder_layers),
            ("height_gain", cfg.height_gain),
        )
        if v is not None
    }
    mcfg = preset(cfg.preset, num_joints=len(modelled), shape_dim=body.shape_dim, **sizes)
    licence = "; ".join(cache.meta["licence"])
    torch.manual_seed(cfg.seed)
    model = MotionPrior(mcfg)
    model.decoder.fixed_shape = training_shape(cache)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best = 0, float("inf")
    average = WeightAverage(model, cfg.ema) if cfg.ema else None
    metrics_path = out / "metrics.jsonl"
    if cfg.resume and (out / "ckpt").exists():
        meta, _ = read_checkpoint(out / "ckpt" / "last.safetensors")
        if with_defaults(meta["config"]) != asdict(mcfg):
            raise PrimocapError(
                "the run was started with another model config; use the same --preset and --dropout", out
            )
        if Normalisation(**meta["normalisation"]) != norm:
            raise PrimocapError(
                f"the run was started with another normalisation ({meta['normalisation']})",
                out,
                hint="resume with its --frames, --canonical-heading, --height-ref (None before that option) and --window-s",
            )
        step, best, _ = load_run_state(out, model, opt, average)
        truncate_metrics(metrics_path, step)
        print(f"resuming {out} at step {step}")
    else:
        if cfg.init is not None:
            init_weights(model, cfg.init, asdict(mcfg), body)
            average = WeightAverage(model, cfg.ema) if cfg.ema else None
        if info.main:
            clear_run(out)
            write_text_atomic(out / "config.json", json.dumps(jsonable(asdict(cfg)), indent=1))
    D.barrier(info)
    net = D.wrap(model, info)
    train = WindowSampler(
        cache,
        "train",
        modelled,
        norm,
        mirror=True,
        seed=cfg.seed,
        still=cfg.still,
        balance=cfg.balance,
        tpose=cfg.tpose,
        tpose_rotations=body.t_pose(),
        **motion_augmentations(asdict(cfg), body),
    )
    val = (
        WindowSampler(cache, "val", modelled, val_norm, mirror=False, seed=cfg.seed + 1)
        if cache.clip_indices("val")
        else None
    )
    t_start = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc="train prior", unit="step", disable=None if info.main else True)
    model.train()
    last_log = None

    shape = model.decoder.fixed_shape
    shape = None if shape is None else [float(x) for x in shape]

    def meta_now():
        return prior_meta(mcfg, norm, body, licence, step, {"train": jsonable(asdict(cfg))}) | {"decoder_shape": shape}

    def checkpoint(kind):
        save_checkpoint(out / f"{kind}.safetensors", model, meta_now())

    while step < cfg.steps:
        torch.manual_seed(cfg.seed * 1000003 + step * info.world + info.rank)  # exact resumes
        batch = train.batch(step * info.world + info.rank, cfg.batch_size)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        gen = torch.Generator().manual_seed(cfg.seed * 1000003 + step)
        shares = cfg.grad_share_every > 0 and (step + 1) % cfg.grad_share_every == 0
        losses = training_step(
            net,
            model,
            opt,
            batch,
            body,
            modelled,
            norm,
            cfg.weights,
            step,
            cfg.vertex_frames,
            gen,
            bf16=cfg.bf16,
            grad_clip=cfg.grad_clip,
            grad_shares=shares,
        )
        if average is not None:
            average.update(model)
        step += 1
        bar.update()
        if info.main and (step % cfg.log_every == 0 or step % cfg.val_every == 0 or step == cfg.steps):
            rec = {"step": step, "lr": opt.param_groups[0]["lr"], "time_s": round(time.time() - t_start, 1)}
            rec.update({k: float(v.detach()) for k, v in losses.items()})
            if val is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                if average is not None:  # the step's own weights too, beside the average's
                    scores = validate(model, val, body, modelled, norm, cfg)
                    rec.update({k.replace("val_", "step_val_", 1): v for k, v in scores.items()})
                with averaged(model, average):
                    rec.update(validate(model, val, body, modelled, norm, cfg))
                    if rec["val_mpjpe_mm"] < best:
                        best = rec["val_mpjpe_mm"]
                        checkpoint("best")
            with open(metrics_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            last_log = rec
            bar.set_postfix(loss=f"{rec['total']:.4f}", rec=f"{rec['rec_pose']:.4f}", kl=f"{rec['kl']:.1f}")
        stop = D.any_flag(cfg.max_minutes is not None and (time.time() - t_start) / 60 > cfg.max_minutes, info)
        if info.main and (step % cfg.ckpt_every == 0 or step == cfg.steps or stop):
            save_run_state(out, model, meta_now(), opt, step, best, average)
        if stop:
            print(f"stopping after {cfg.max_minutes} minutes at step {step}")
            break
    bar.close()
    if info.main:
        if not (out / "best.safetensors").exists():
            with averaged(model, average):
                checkpoint("best")
        plot_metrics(metrics_path, out / "loss.png")
        if last_log:
            print(json.dumps(last_log))
    D.barrier(info)
    D.teardown(info)
    return out


def training_step(
    net,
    model,
    opt,
    batch: Batch,
    body,
    modelled,
    norm: Normalisation,
    weights: LossWeights,
    step: int,
    vertex_frames: int,
    gen: torch.Generator,
    bf16: bool | None = None,
    grad_clip: float = 1.0,
    grad_shares: bool = False,
) -> dict[str, torch.Tensor]:
    """One stage-1 step on ``batch``: forward (``net``, e.g. DDP-wrapped ``model``) under optional
    bf16 autocast (None: where native, :func:`primocap.runtime.native_bf16`), the losses of eqs.
    (2)-(4) (joint positions on every frame unless ``weights.joints`` is 0, the same with the true
    root where ``weights.local_joints`` is not 0, per-vertex on ``vertex_frames`` random frames, 0:
    none), backward, gradient clipping and the optimiser step. -> the loss terms, ``grad_norm``, the gradient
    norm before clipping, and with ``grad_shares`` ``share_TERM``: each weighted term's gradient
    norm over the sum of them (one extra backward pass per term)."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=native_bf16() if bf16 is None else bf16):
        dec, mu, logvar = net(batch.pose6d, batch.trans, batch.t, batch.beta)
    dec = decoded_float(dec)
    vt = vertex_loss(body, dec, batch, modelled, norm, vertex_frames, gen) if vertex_frames else None
    jt = joint_loss(body, dec, batch, norm) if weights.joints else None
    lt = joint_loss(body, dec, batch, norm, local=True) if weights.local_joints else None
    losses, weighted = prior_losses(
        dec, mu.float(), logvar.float(), batch.pose6d, batch.trans, weights, step, vt, jt, lt
    )
    opt.zero_grad(set_to_none=True)
    if grad_shares:
        params = [p for p in model.parameters() if p.requires_grad]
        norms = {}
        for k, v in weighted.items():
            if not v.requires_grad:  # a constant term (e.g. the duration prior with fixed segments)
                norms[k] = torch.zeros(())
                continue
            g = torch.autograd.grad(v, params, retain_graph=True, allow_unused=True)
            norms[k] = torch.sqrt(sum((x.float() ** 2).sum() for x in g if x is not None))
        total = sum(norms.values()) + 1e-12
        losses.update({f"share_{k}": v / total for k, v in norms.items()})
    losses["total"].backward()
    losses["grad_norm"] = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip).detach()  # before clipping
    opt.step()
    return losses


@torch.no_grad()
def validate(model, sampler: WindowSampler, body, modelled, norm, cfg) -> dict:
    model.eval()
    rows, recs = [], []
    for i in range(cfg.val_batches):
        b = sampler.batch(10_000_000 + i, cfg.batch_size)
        dec, mu, lv = model(b.pose6d, b.trans, b.t, b.beta, sample=False)
        recs.append(float((dec.pose6d - b.pose6d).pow(2).mean()))
        rows.append(batch_errors(body, dec, b, norm))
    model.train()
    out = {"val_rec_pose": float(np.mean(recs))}
    out.update({f"val_{k}": float(np.mean([r[k] for r in rows])) for k in rows[0]})
    return out


def batch_errors(body, dec, b: Batch, norm: Normalisation) -> dict[str, float]:
    """:func:`primocap.body.metrics.motion_errors` of the decoded batch against its ground truth
    (``mpjpe_mm``: global MPJPE over all body joints, ``local_mm``, ``root_mm``, ``root_deg``)."""
    s = norm.trans_scale
    return motion_errors(body, dec.pose6d, dec.trans * s, b.pose6d, b.trans * s, b.beta)

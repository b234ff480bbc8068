"""Self-describing checkpoints in safetensors (no pickle): weights + JSON metadata.

Metadata: ``kind`` (``motion-prior``), ``config`` (the PriorConfig fields), ``normalisation``,
``body_model``, ``joint_names`` (all joints of the body) and ``modelled_joints``, ``licence``
(of the training data), ``step``, plus free ``extra``. Loading is strict: every weight must
match the architecture the config describes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path
from primocap.model.config import Normalisation, PriorConfig


def save_checkpoint(path, module: torch.nn.Module | dict, meta: dict, force: bool = True) -> Path:
    """Write ``module``'s state dict (or a state dict) and ``meta`` to ``path`` atomically."""
    path = Path(path)
    state = module.state_dict() if isinstance(module, torch.nn.Module) else module
    tensors = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    with atomic_path(path, force=force) as tmp:
        save_file(tensors, str(tmp), metadata={"primocap": json.dumps(meta)})
    return path


def widen_mlp(state: dict, model: torch.nn.Module, prefix: str) -> dict:
    """``state`` with the :func:`~primocap.model.layers.mlp` under ``prefix`` grown to ``model``'s widths.

    Every ``Linear`` of the MLP keeps its old block ``W[:o, :i]`` (and bias ``b[:o]``); the new
    rows (new hidden units) keep ``model``'s own random initialisation, and the new columns of the
    old rows (what the new units feed into kept units and the output) are zero. The grown MLP
    computes exactly the old function, and the zero columns get gradients at once (the new units'
    activations are not zero). Entries outside ``prefix`` are returned unchanged.

    Args:
        state: a checkpoint's state dict (the narrower MLP).
        model: the module to load, holding the wider MLP under ``prefix``.
        prefix: e.g. ``"decoder.primitive."``.

    Raises:
        PrimocapError: an MLP tensor that is not 1-D / 2-D or would shrink.
    """
    target = model.state_dict()
    out = dict(state)
    for key, new in target.items():
        if not key.startswith(prefix) or key not in state or state[key].shape == new.shape:
            continue
        old = state[key]
        if old.dim() != new.dim() or old.dim() > 2 or any(a > b for a, b in zip(old.shape, new.shape)):
            raise PrimocapError(f"cannot grow {key} from {tuple(old.shape)} to {tuple(new.shape)}")
        grown = new.detach().clone().to(old.dtype)
        if old.dim() == 1:
            grown[: old.shape[0]] = old
        else:
            o, i = old.shape
            grown[:o, :i] = old
            grown[:o, i:] = 0.0
        out[key] = grown
    return out


def read_checkpoint(path) -> tuple[dict, dict]:
    """-> (metadata dict, state dict)."""
    path = Path(path)
    if not path.exists():
        raise PrimocapError("checkpoint not found", path)
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get("primocap")
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise PrimocapError(f"not a readable safetensors checkpoint ({e})", path) from None
    if raw is None:
        raise PrimocapError("not a primocap checkpoint (no metadata)", path)
    try:
        meta = json.loads(raw)
    except ValueError as e:
        raise PrimocapError(f"checkpoint metadata is not valid JSON ({e})", path) from None
    if not isinstance(meta, dict):
        raise PrimocapError("checkpoint metadata is not a JSON object", path)
    return meta, state


def prior_meta(cfg: PriorConfig, norm: Normalisation, body, licence, step: int, extra: dict | None = None) -> dict:
    return {
        "kind": "motion-prior",
        "config": asdict(cfg),
        "normalisation": asdict(norm),
        "body_model": body.body_id,
        "joint_names": body.joint_names,
        "modelled_joints": [body.joint_names[i] for i in body.modelled_indices],
        "licence": licence,
        "step": step,
        "extra": extra or {},
    }


def load_prior(path, body=None, map_location="cpu"):
    """-> (MotionPrior in eval mode, metadata). Checks the body model and joint set if ``body`` is given."""
    from primocap.model.prior import MotionPrior

    meta, state = read_checkpoint(path)
    if meta.get("kind") != "motion-prior":
        raise PrimocapError(f"checkpoint holds a {meta.get('kind')!r}, not a motion prior", path)
    check_body(meta, body, path)
    cfg = config_from_meta(meta, path)
    model = MotionPrior(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise PrimocapError(f"checkpoint weights do not match its config ({str(e).splitlines()[0]})", path) from None
    model.decoder.fixed_shape = decoder_shape(meta, cfg, path)
    return model.to(map_location).eval(), meta


def decoder_shape(meta: dict, cfg: PriorConfig, path=None) -> torch.Tensor | None:
    """The prior's ``fixed_shape`` from its metadata: ``decoder_shape``, the one body shape of
    its training motions (null: they had several, and it decodes with the shape it is given).
    A checkpoint written before the entry decodes as it did then, with the shape it is given."""
    shape = meta.get("decoder_shape")
    if shape is None:
        return None
    if not isinstance(shape, list) or len(shape) != cfg.shape_dim:
        raise PrimocapError(f"checkpoint decoder_shape must be null or {cfg.shape_dim} numbers, got {shape!r}", path)
    return torch.tensor(shape, dtype=torch.float32)


def deepen_encoder(state: dict, model: torch.nn.Module, prefix: str) -> dict:
    """``state`` with the transformer encoder under ``prefix`` (``...encoder.layers.``) deepened
    to ``model``'s layers.

    The checkpoint's layers keep their weights; each new layer (after them, before any final
    norm) takes ``model``'s own initialisation with its attention output projection and its
    feed-forward output layer zeroed: a pre-norm layer adds both to its input, so it starts as
    the identity and the deeper encoder computes the checkpoint's function. The zeroed layers
    get gradients at once (their inputs are not zero). Entries outside ``prefix`` are returned
    unchanged.
    """
    out = dict(state)
    for key, new in model.state_dict().items():
        if not key.startswith(prefix) or key in state:
            continue
        init = new.detach().clone()
        if key.split(".", len(prefix.split(".")))[-1] in (
            "self_attn.out_proj.weight",
            "self_attn.out_proj.bias",
            "linear2.weight",
            "linear2.bias",
        ):
            init.zero_()
        out[key] = init
    return out


def regain_height(state: dict, was: float, now: float, key: str = "encoder.frame.0.weight") -> dict:
    """``state`` with the motion encoder's first layer (``key``, ``(d_model, frame_dim)``) taking
    root heights multiplied by ``now`` instead of ``was`` (:attr:`PriorConfig.height_gain`): the
    height's column (the last input) divided by ``now / was``, so the encoder computes the same
    function. Other entries are returned unchanged."""
    out = dict(state)
    w = state[key].clone()
    w[:, -1] *= was / now
    out[key] = w
    return out


def config_from_meta(meta: dict, path) -> PriorConfig:
    try:
        return PriorConfig(**meta["config"])
    except (KeyError, TypeError) as e:
        raise PrimocapError(
            f"checkpoint config is missing or does not match this primocap version ({e})", path
        ) from None


def check_body(meta: dict, body, path) -> None:
    missing = [k for k in ("body_model", "modelled_joints", "config") if k not in meta]
    if missing:
        raise PrimocapError(f"checkpoint metadata lacks {', '.join(missing)}", path)
    if body is None:
        return
    if meta["body_model"] != body.body_id:
        raise PrimocapError(f"checkpoint was trained for body model {meta['body_model']!r}, not {body.body_id!r}", path)
    modelled = [body.joint_names[i] for i in body.modelled_indices]
    if meta["modelled_joints"] != modelled:
        raise PrimocapError("checkpoint models a different joint set than the body model", path)


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's bytes (a checkpoint's identity, e.g. the prior an encoder was trained into)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_encoder(path, body=None):
    """-> (PointCloudEncoder in eval mode, metadata), strictly loaded."""
    from primocap.model.pointnet import PointCloudEncoder, PointEncoderConfig

    meta, state = read_checkpoint(path)
    if meta.get("kind") != "pointcloud-encoder":
        raise PrimocapError(f"checkpoint holds a {meta.get('kind')!r}, not a point-cloud encoder", path)
    check_body(meta, body, path)
    pc = meta.get("pointnet", {})
    pcfg = PointEncoderConfig(
        widths=tuple(pc.get("widths", (64, 128, 128))),
        max_points=pc.get("max_points", 256),
        heading=pc.get("heading", False),
        heading_points=pc.get("heading_points", 96),
        height=pc.get("height", False),
    )
    enc = PointCloudEncoder(config_from_meta(meta, path), pcfg)
    try:
        enc.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise PrimocapError(f"checkpoint weights do not match its config ({str(e).splitlines()[0]})", path) from None
    return enc.eval(), meta

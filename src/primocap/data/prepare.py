"""Import a motion corpus once into a compact cache, and the named dataset splits.

Cache layout (a folder, written atomically)::

    CACHE/meta.json        body model, joint names, licence, clip table (name, split, fps, frames, source)
    CACHE/rot6d.npy        (N, J, 6) float16  local rotations, 6D (primocap.geometry.rotations)
    CACHE/trans.npy        (N, 3)    float32  root translation, metres
    CACHE/times.npy        (N,)      float32  seconds from each clip's start
    CACHE/shapes.npy       (C, S)    float32  body shape per clip
    CACHE/offsets.npy      (C + 1,)  int64    clip c is frames offsets[c]:offsets[c+1]

Splits (Bandai Namco Research Motion Dataset 1 and 2): the training corpus is dataset 2 plus
dataset 1 except the styles in :data:`VAL_STYLES` and :data:`TEST_STYLES`; dataset 1's
:data:`VAL_STYLES` are the validation split used during training, and :data:`TEST_STYLES`
are held out for evaluation (never used for training or model selection).
"""

from __future__ import annotations

import json
import re
import tarfile
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from primocap.errors import PrimocapError
from primocap.geometry.rotations import rotmat_to_6d, sixd_to_rotmat
from primocap.io.atomic import atomic_path

VAL_STYLES = ("happy",)
TEST_STYLES = ("chimpira", "musical", "proud")
BANDAI_LICENCE = (
    "CC-BY-NC-4.0: Bandai Namco Research Motion Dataset 1 and 2, (c) Bandai Namco Research Inc. "
    "(https://creativecommons.org/licenses/by-nc/4.0/)"
)
_BANDAI_RE = re.compile(r"dataset-(\d)_(.+)_([a-z\-]+)_(\d+)\.bvh$")


def bandai_split(name: str) -> str:
    """'train', 'val' or 'test' for a Bandai Namco file name (``dataset-N_CONTENT_STYLE_NNN.bvh``)."""
    m = _BANDAI_RE.search(Path(name).name)
    if not m:
        return "train"
    ds, _content, style, _ = m.groups()
    if ds == "1" and style in TEST_STYLES:
        return "test"
    if ds == "1" and style in VAL_STYLES:
        return "val"
    return "train"


AMASS_LICENCE = "AMASS (see its licence, https://amass.is.tue.mpg.de/license.html)"


def licence_for(name: str) -> str:
    if name.endswith(".npz"):
        return AMASS_LICENCE
    return BANDAI_LICENCE if _BANDAI_RE.search(Path(name).name) else "see source"


def iter_sources(sources: list[str | Path], npz: bool = False) -> Iterator[tuple[str, bytes]]:
    """(name, bytes) of every BVH in files, folders (recursive) and .tar/.tar.xz archives; with
    ``npz``, also (path, b"") of every AMASS ``.npz`` in files and folders (read by the worker)."""
    for src in sources:
        src = Path(src)
        if not src.exists():
            raise PrimocapError("source not found", src)
        if src.is_dir():
            files = sorted(list(src.rglob("*.bvh")) + (list(src.rglob("*.npz")) if npz else []))
            if not files:
                raise PrimocapError("no .bvh files in folder" + (" (nor .npz)" if npz else ""), src)
            for f in files:
                yield str(f), (b"" if f.suffix == ".npz" else f.read_bytes())
        elif src.name.endswith((".tar", ".tar.xz", ".tar.gz", ".tgz")):
            try:
                with tarfile.open(src) as tf:
                    for member in tf:
                        if member.isfile() and member.name.endswith(".bvh"):
                            yield member.name, tf.extractfile(member).read()
            except (tarfile.TarError, EOFError, OSError) as e:
                raise PrimocapError(f"cannot read archive ({e})", src) from None
        elif src.suffix.lower() == ".bvh":
            yield str(src), src.read_bytes()
        elif src.suffix.lower() == ".npz":
            if not npz:
                raise PrimocapError(
                    "AMASS .npz sources need the body they were fitted with: pass --source-body smplh "
                    "--source-body-path MODEL",
                    src,
                )
            yield str(src), b""
        else:
            raise PrimocapError("unsupported source (expected .bvh, .npz, a folder or a .tar.xz of BVH files)", src)


@dataclass
class MotionCache:
    """A prepared corpus, memory-mapped."""

    root: Path
    meta: dict
    rot6d: np.ndarray
    trans: np.ndarray
    times: np.ndarray
    shapes: np.ndarray
    offsets: np.ndarray

    @staticmethod
    def load(root: str | Path) -> MotionCache:
        root = Path(root)
        if not (root / "meta.json").exists():
            raise PrimocapError("not a primocap motion cache (no meta.json); run `primocap data prepare`", root)
        try:
            meta = json.loads((root / "meta.json").read_text())
            arrays = {
                k: np.load(root / f"{k}.npy", mmap_mode="r", allow_pickle=False)
                for k in ("rot6d", "trans", "times", "shapes", "offsets")
            }
        except (OSError, ValueError, json.JSONDecodeError) as e:
            raise PrimocapError(f"corrupt motion cache ({e})", root) from None
        return MotionCache(root=root, meta=meta, **arrays)

    @property
    def clips(self) -> list[dict]:
        return self.meta["clips"]

    def clip_indices(self, split: str | None) -> list[int]:
        return [i for i, c in enumerate(self.clips) if split in (None, "all") or c["split"] == split]

    def clip(self, c: int):
        """(rotations (T,J,3,3) float32 torch, trans (T,3), times (T,), shape (S,)) of clip ``c``."""
        a, b = int(self.offsets[c]), int(self.offsets[c + 1])
        rot = sixd_to_rotmat(torch.from_numpy(np.asarray(self.rot6d[a:b], dtype=np.float32)))
        return (
            rot,
            torch.from_numpy(np.array(self.trans[a:b])),
            torch.from_numpy(np.array(self.times[a:b])),
            torch.from_numpy(np.array(self.shapes[c])),
        )

    def motion(self, c: int):
        from primocap.data.motion import Motion

        rot, tr, t, sh = self.clip(c)
        info = self.clips[c]
        return Motion(
            t.double().numpy(),
            rot.numpy(),
            tr.numpy(),
            sh.numpy(),
            self.meta["body_model"],
            self.meta["joint_names"],
            info["source"],
            info["licence"],
        )


def _retarget_one(args):
    name, data, target, source = args
    from primocap.data.retarget import retarget_bvh

    torch.set_num_threads(1)
    body = _worker_body(*target)
    if name.endswith(".npz"):  # an AMASS clip on the SMPL-family source body, transferred onto `body`
        from primocap.data.amass import amass_motion
        from primocap.data.transfer import transfer_motion

        src_body = _worker_body(*source)
        m = transfer_motion(amass_motion(Path(name), src_body), src_body, body, licence=AMASS_LICENCE)
        fps = 1.0 / float(np.median(np.diff(m.timestamps))) if m.num_frames > 1 else 30.0
    else:
        from primocap.data.bvh import parse_bvh_text

        bvh = parse_bvh_text(data.decode("utf-8", errors="replace"), path=name)
        m = retarget_bvh(bvh, body, licence=licence_for(name))
        fps = bvh.fps
    r6 = rotmat_to_6d(torch.from_numpy(m.rotations)).numpy().astype(np.float16)
    return name, r6, m.trans, (m.timestamps - m.timestamps[0]).astype(np.float32), m.shape, fps


_BODY = {}


def _worker_body(kind, path=None):
    key = (kind, None if path is None else str(path))
    if key not in _BODY:
        from primocap.body.registry import load_body

        _BODY[key] = load_body(kind, resolution="decimated", path=path)
    return _BODY[key]


def prepare_cache(
    sources: list[str | Path],
    out: str | Path,
    body: str = "anny",
    workers: int = 2,
    force: bool = False,
    limit: int | None = None,
    source_body: tuple[str, str | Path] | None = None,
    body_path: str | Path | None = None,
) -> Path:
    """Retarget every BVH in ``sources`` (and, given ``source_body`` = (kind, model file) of an
    SMPL-family body, every AMASS npz) onto ``body`` (``body_path``: its model file for the SMPL
    family) and write a :class:`MotionCache` at ``out``."""
    out = Path(out)
    if out.exists() and not force:
        raise PrimocapError("output exists; pass --force to overwrite it", out)
    target = (body, None if body_path is None else str(body_path))
    b = _worker_body(*target)  # fail early (and once) on a bad model file
    if source_body is not None:
        _worker_body(*source_body)  # fail early (and once) on a bad model file
    items = list(iter_sources(sources, npz=source_body is not None))
    if limit:
        items = items[:limit]
    if not items:
        raise PrimocapError("no motion files found in the sources")
    results, errors = [], []
    src = None if source_body is None else (source_body[0], str(source_body[1]))
    jobs = [(n, d, target, src) for n, d in items]
    bar = tqdm(total=len(jobs), desc="retargeting", unit="clip", disable=None)
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            futs = [ex.submit(_retarget_one, j) for j in jobs]
            for f in futs:
                try:
                    results.append(f.result())
                except PrimocapError as e:
                    errors.append(str(e))
                bar.update()
    else:
        for j in jobs:
            try:
                results.append(_retarget_one(j))
            except PrimocapError as e:
                errors.append(str(e))
            bar.update()
    bar.close()
    for e in errors:
        print(f"skipped: {e}")
    if not results:
        raise PrimocapError("no clip could be imported")
    offsets = np.cumsum([0] + [len(r[1]) for r in results]).astype(np.int64)
    clips = [
        {
            "name": Path(n).name,
            "source": n,
            "split": bandai_split(n),
            "fps": float(fps),
            "frames": len(r6),
            "licence": licence_for(n),
        }
        for n, r6, _, _, _, fps in results
    ]
    licences = sorted({c["licence"] for c in clips})
    meta = {
        "format": "primocap-motion-cache-1",
        "body_model": b.body_id,
        "joint_names": b.joint_names,
        "licence": licences,
        "clips": clips,
        "skipped": errors,
    }
    with atomic_path(out, force=force) as tmp:
        tmp.mkdir()
        np.save(tmp / "rot6d.npy", np.concatenate([r[1] for r in results]))
        np.save(tmp / "trans.npy", np.concatenate([r[2] for r in results]).astype(np.float32))
        np.save(tmp / "times.npy", np.concatenate([r[3] for r in results]))
        np.save(tmp / "shapes.npy", np.stack([r[4] for r in results]).astype(np.float32))
        np.save(tmp / "offsets.npy", offsets)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        (tmp / "LICENCE.txt").write_text("\n".join(licences) + "\n")
    return out

"""Atomic output: write to a temporary file beside the target, then rename.

An interrupted write leaves either the old state (nothing, or the previous file when
``force`` was given) or a complete file, never a partial one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from primocap.errors import PrimocapError


def check_output_path(path: str | Path, force: bool) -> Path:
    """Refuse to overwrite an existing user file unless ``force`` is set."""
    path = Path(path)
    if path.exists() and not force:
        raise PrimocapError("output exists; pass --force to overwrite it", path)
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise PrimocapError(f"cannot write here: {parent} is a file, not a folder", path)
            break
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path, force: bool = True) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    Works for files and for folders (whatever the body of the ``with`` creates at the
    temporary path). On an exception the temporary is removed and the target is untouched.
    """
    path = check_output_path(path, force)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    except OSError as e:
        raise PrimocapError(f"cannot write the output ({e.strerror or e})", path) from None
    target_tmp = tmp / path.name
    try:
        yield target_tmp
        if not target_tmp.exists():
            raise RuntimeError(f"nothing was written to {target_tmp}")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(target_tmp, (0o777 if target_tmp.is_dir() else 0o666) & ~umask)
        if path.is_dir() and not path.is_symlink():
            old = tmp / (path.name + ".old")
            os.replace(path, old)
            os.replace(target_tmp, path)
        else:
            os.replace(target_tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def save_npz_atomic(path: str | Path, force: bool = True, **arrays) -> Path:
    """``np.savez_compressed`` through :func:`atomic_path` (no pickled objects allowed)."""
    import numpy as np

    path = Path(path)
    with atomic_path(path, force=force) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    return path


def write_text_atomic(path: str | Path, text: str, force: bool = True) -> Path:
    path = Path(path)
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(text)
    return path

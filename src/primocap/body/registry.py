"""Build a body model by name: ``anny`` (default), ``smpl``/``smplh``/``smplx`` (user file), ``synthetic``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from primocap.body.base import BodyModel
from primocap.errors import PrimocapError

BODIES = ("anny", "smpl", "smplh", "smplx", "synthetic")
BodyName = Literal["anny", "smpl", "smplh", "smplx", "synthetic"]


@dataclass
class BodyArgs:
    """The body model a command works on (every trained model is tied to one: its checkpoint
    names it)."""

    body: BodyName = "anny"
    """Body model: Anny (embedded default), an SMPL-family model file you supply, or the tiny
    synthetic test body."""
    body_path: Path | None = None
    """Model file for --body smpl/smplh/smplx (.npz preferred, .pkl accepted)."""

    def load_body(self, resolution: str = "decimated") -> BodyModel:
        return load_body(self.body, resolution=resolution, path=self.body_path)


def load_body(name: str = "anny", resolution: str = "decimated", path: str | Path | None = None) -> BodyModel:
    """A body model.

    Args:
        name: ``anny`` | ``smpl`` | ``smplh`` | ``smplx`` | ``synthetic``.
        resolution: for Anny, ``"full"`` (13,718 vertices) or ``"decimated"`` (1,229).
        path: the model file for the SMPL family (required there).
    """
    if name == "anny":
        from primocap.body.anny import AnnyBody

        return AnnyBody(resolution)
    if name in ("smpl", "smplh", "smplx"):
        if path is None:
            raise PrimocapError(
                f"--body {name} needs the model file you downloaded",
                hint="pass --body-path FILE (.npz preferred, .pkl accepted); SMPL files cannot ship with primocap",
            )
        from primocap.body.smpl import SMPLBody

        return SMPLBody.from_file(path, kind=name)
    if name == "synthetic":
        from primocap.body.synthetic import make_tiny_body

        return make_tiny_body()
    raise PrimocapError(f"unknown body model {name!r}; choose from {', '.join(BODIES)}")

"""Body models behind one interface: :class:`primocap.body.base.BodyModel`.

Backends: Anny (default, :mod:`primocap.body.anny`), SMPL/SMPL-H/SMPL-X from user files
(:mod:`primocap.body.smpl`), a tiny synthetic body for tests (:mod:`primocap.body.synthetic`).
Use :func:`primocap.body.registry.load_body` to build one by name.
"""

from primocap.body.base import BodyModel, BodyOutput

__all__ = ["BodyModel", "BodyOutput"]

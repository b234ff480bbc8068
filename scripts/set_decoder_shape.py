"""Record in a motion prior checkpoint written before the ``decoder_shape`` entry the one body
shape of the training clips of the cache it was trained on, so that it decodes every motion with
that shape (``ImplicitDecoder.fixed_shape``; ``train prior`` writes the entry itself now).

    python scripts/set_decoder_shape.py CKPT CACHE --out OUT [--force]

The weights are copied unchanged. Refused when the cache's training clips have several shapes.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("cache", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args()
    from primocap.data.prepare import MotionCache
    from primocap.errors import PrimocapError
    from primocap.model.checkpoint import read_checkpoint, save_checkpoint
    from primocap.train.prior import training_shape

    meta, state = read_checkpoint(a.checkpoint)
    if meta.get("kind") != "motion-prior":
        raise PrimocapError("not a motion prior checkpoint", a.checkpoint)
    shape = training_shape(MotionCache.load(a.cache))
    if shape is None:
        raise PrimocapError("the cache's training clips have several body shapes", a.cache)
    meta["decoder_shape"] = [float(x) for x in shape]
    save_checkpoint(a.out, state, meta, force=a.force)
    print(f"wrote {a.out}: decoder_shape {meta['decoder_shape']}")


if __name__ == "__main__":
    main()

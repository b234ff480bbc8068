"""CPU numerics shared by training and capture (no primocap imports: any layer may use it)."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch


def configure_cpu(threads: int | None = None) -> None:
    """For scripts: set torch's intra-op thread count (None: leave it) and flush denormal floats
    to zero for the rest of the process (library code uses :func:`denormals_flushed`).

    Tiny values (the blending weights of far primitives and their gradients) fall into the
    denormal range, where x86 arithmetic is 10-100 times slower; flushing them changes results by
    less than 1e-38 and made a float32 step of a prior that decodes every primitive at every frame
    2.3 times faster (``benchmarks/bench_train_step.py``)."""
    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


@contextlib.contextmanager
def denormals_flushed() -> Iterator[None]:
    """Flush denormal floats to zero inside the block (see :func:`configure_cpu`), and stop
    flushing them after it: a training run called from Python leaves IEEE arithmetic as it was."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU computes bf16 matrix products in hardware (AVX512-BF16 or AMX; Linux
    only, False elsewhere). Without it, bf16 autocast falls back to slow reference kernels."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags.split() for f in ("avx512_bf16", "amx_bf16"))


def side_by_side(fn: Callable, items: Sequence) -> list:
    """``[fn(x) for x in items]``, the items run side by side on torch's intra-op threads: with
    n > 1 of them and more than one item, on min(n, len(items)) Python threads, each op then on
    one thread (restored after). For independent jobs of many small ops, such as the fits of a
    capture, whose ops gain little from a second thread each. Results in order; the first
    exception raised is re-raised."""
    n = torch.get_num_threads()
    if n <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(min(n, len(items))) as pool:
            return list(pool.map(fn, items))
    finally:
        torch.set_num_threads(n)

"""CPU numerics shared by training and capture (no primocap imports: any layer may use it)."""

from __future__ import annotations

import functools
from pathlib import Path

import torch


def configure_cpu(threads: int | None = None) -> None:
    """Set torch's intra-op thread count (None: leave it) and flush denormal floats to zero.

    Tiny gradients (and Adam's moments) fall into the denormal range, where x86 arithmetic is
    10-100 times slower; flushing them changes results by less than 1e-38 and, on CPUs without
    native bf16, makes a float32 prior step about 2.5 times faster (``benchmarks/bench_train_step.py``)."""
    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU computes bf16 matrix products in hardware (AVX512-BF16 or AMX; Linux
    only, False elsewhere). Without it, bf16 autocast falls back to slow reference kernels."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags.split() for f in ("avx512_bf16", "amx_bf16"))

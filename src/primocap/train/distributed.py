"""Optional data-parallel training under ``torchrun`` (gloo: the training tensors live on the CPU).

Without ``torchrun`` (no ``WORLD_SIZE`` in the environment) everything is a no-op: rank 0 of 1.
Each rank draws its own windows (step * world + rank); rank 0 alone logs and writes files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group("gloo")  # nccl only reduces CUDA tensors; training runs on the CPU
    return DistInfo(dist.get_rank(), dist.get_world_size())


def wrap(model: torch.nn.Module, info: DistInfo) -> torch.nn.Module:
    if info.world <= 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model)


def barrier(info: DistInfo) -> None:
    if info.world > 1:
        dist.barrier()


def any_flag(flag: bool, info: DistInfo) -> bool:
    """True on every rank if ``flag`` is True on any rank (keeps ranks stopping together)."""
    if info.world <= 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def teardown(info: DistInfo) -> None:
    if info.world > 1 and dist.is_initialized():
        dist.destroy_process_group()

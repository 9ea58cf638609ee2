"""Data parallel training under torchrun: the process group of a run (gloo on the CPU, nccl on
CUDA) and the reductions across its ranks."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

_DIST_TIMEOUT = timedelta(hours=4)  # caching a paper-size dataset keeps ranks waiting


@dataclass(frozen=True)
class DistContext:
    """This process's place in a (possibly single-process) training run.

    Attributes:
        rank: Global rank (0 alone).
        world_size: Number of processes.
        local_rank: Rank on this host (picks the CUDA device).
        device: Where this process trains.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Whether this process logs and writes files (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether a process group is in use."""
        return self.world_size > 1

    def barrier(self) -> None:
        """Wait for every process (no-op alone)."""
        if self.distributed:
            dist.barrier()


def init_distributed(device: str = "cpu") -> DistContext:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank)
    if world > 1:
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
        if not dist.is_initialized():
            backend = "nccl" if dev.type == "cuda" else "gloo"
            dist.init_process_group(backend, timeout=_DIST_TIMEOUT)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
    return DistContext(rank, world, local_rank, dev)


def shutdown_distributed(ctx: DistContext) -> None:
    """Leave the process group, if any."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def mean_across(total: float, count: int, ctx: DistContext) -> float:
    if ctx.distributed:
        t = torch.tensor([total, float(count)], dtype=torch.float64, device=ctx.device)
        dist.all_reduce(t)
        total, count = float(t[0]), int(t[1])
    return total / count if count else math.nan

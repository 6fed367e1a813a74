"""torchrun / DDP plumbing: one process per replica, gloo on CPU, NCCL on GPU.

Run any ``worlddrive train ...`` command under ``torchrun --nproc-per-node N`` and
:func:`setup` reads ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` from the environment and joins the
process group; without those variables it is a single process and nothing is initialised.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistributedContext:
    """This process's place among the replicas."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def is_main_process() -> bool:
    """True in a plain run and in torchrun's rank 0 (the one process that reports)."""
    return int(os.environ.get("RANK", "0")) == 0


def setup(device: str | None = None) -> DistributedContext:
    """Join the torchrun process group if there is one; pick the device (CUDA per local rank, else CPU).

    ``device``: "cpu" or "cuda" to force one; None picks CUDA when available.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device == "cuda"
    if use_cuda:
        torch.cuda.set_device(local_rank)
        chosen = torch.device("cuda", local_rank)
    else:
        chosen = torch.device("cpu")
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return DistributedContext(rank, world_size, local_rank, chosen)


def barrier(context: DistributedContext) -> None:
    if context.enabled:
        dist.barrier()


def mean_across_replicas(values: dict[str, float], context: DistributedContext) -> dict[str, float]:
    """Average scalar metrics over the replicas (for logging); a no-op in a single process."""
    if not context.enabled or not values:
        return values
    keys = sorted(values)
    device = context.device if context.device.type == "cuda" else torch.device("cpu")
    tensor = torch.tensor([values[key] for key in keys], dtype=torch.float64, device=device)
    dist.all_reduce(tensor)
    tensor /= context.world_size
    return dict(zip(keys, tensor.tolist(), strict=True))


def teardown(context: DistributedContext) -> None:
    """Leave the process group (if this process joined one)."""
    if context.enabled and dist.is_initialized():
        dist.destroy_process_group()

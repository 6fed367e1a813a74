"""Sharded data parallel for the TA-DiT: PyTorch FSDP2 (``torch.distributed.fsdp.fully_shard``).

Under torchrun, a phase whose objective holds the DiT (the world-model phase of the ``paper``
presets, :data:`model.training.schedule.TRAINING_RUNTIME`) shards it instead of replicating it:
every DiT block is its own FSDP unit (its parameters are gathered just before the block runs and
freed after it), and the objective's remaining parameters (adapter, trajectory encoder, patch and
time embeddings) form the root unit. Each replica then keeps 1 / world_size of the parameters,
gradients and AdamW state, which is what lets the 1.69 B-parameter DiT train on 80 GB GPUs (the
authors use DeepSpeed ZeRO-2 for the same reason, ``ta_dwm/utils/deepspeed_utils.py``). Gradients
are reduce-scattered, so the replicas stay equal as under DDP. Parameters stay fp32; bf16 is the
trainer's autocast.

Checkpoints stay single-file and unsharded: :func:`full_state` gathers the full state dicts of the
objective and its optimiser (``torch.distributed.checkpoint.state_dict``) to rank 0, and
:func:`load_full_state` shards a full one back onto every replica, so a sharded run resumes from
its own ``state.pt`` and its ``--out`` checkpoint is an ordinary one.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.distributed.checkpoint.state_dict import StateDictOptions, get_state_dict, set_state_dict
from torch.distributed.fsdp import fully_shard
from torch.distributed.tensor import DTensor

from model.training.distributed import DistributedContext


def dit_blocks(module: nn.Module) -> list[nn.Module]:
    """The transformer blocks of every CogVideoX transformer inside ``module`` (the FSDP units)."""
    blocks: list[nn.Module] = []
    for child in module.modules():
        found = getattr(child, "transformer_blocks", None)
        if isinstance(found, nn.ModuleList):
            blocks.extend(found)
    return blocks


def shard(objective: nn.Module, context: DistributedContext) -> nn.Module:
    """``fully_shard`` each DiT block, then the objective as the root unit (in place; returns it)."""
    if not context.enabled:
        raise ValueError("sharding needs a process group: run under torchrun with 2 or more processes")
    blocks = dit_blocks(objective)
    if not blocks:
        raise ValueError("sharding='fsdp' is for objectives that hold a DiT; this one has no blocks")
    for block in blocks:
        fully_shard(block)
    fully_shard(objective)
    return objective


def is_sharded(module: nn.Module) -> bool:
    """Whether any parameter of ``module`` is a DTensor shard."""
    return any(isinstance(p, DTensor) for p in module.parameters())


def full_state(objective: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[dict, dict]:
    """Full (unsharded, CPU) state dicts of the objective and optimiser on rank 0; empty on the
    others. Every replica must call it (it gathers)."""
    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    return get_state_dict(objective, optimizer, options=options)


def load_full_state(
    objective: nn.Module, optimizer: torch.optim.Optimizer, model_state: dict, optimizer_state: dict
) -> None:
    """Shard full state dicts (as :func:`full_state` wrote them, loaded on every replica) back in."""
    set_state_dict(
        objective,
        optimizer,
        model_state_dict=model_state,
        optim_state_dict=optimizer_state,
        options=StateDictOptions(full_state_dict=True),
    )


def full_tensor(value: torch.Tensor) -> torch.Tensor:
    """A DTensor's full value (a collective: every replica calls it); other tensors as they are."""
    return value.full_tensor() if isinstance(value, DTensor) else value


def local_numel(module: nn.Module) -> int:
    """Trainable elements this replica holds (a shard's local part under FSDP)."""
    total = 0
    for parameter in module.parameters():
        if parameter.requires_grad:
            local = parameter.to_local() if isinstance(parameter, DTensor) else parameter
            total += local.numel()
    return total


def gathered_state(module: nn.Module) -> dict[str, Any]:
    """``module.state_dict()`` with every DTensor gathered to its full value, on CPU (every replica
    calls it; every replica gets the full values)."""
    return {name: full_tensor(value).detach().cpu() for name, value in module.state_dict().items()}


def is_sharded_tensor(value: object) -> bool:
    """Whether ``value`` is a DTensor (a sharded parameter or buffer)."""
    return isinstance(value, DTensor)

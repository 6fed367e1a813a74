"""The resumable training loop every phase shares.

A phase supplies an :class:`Objective`: an ``nn.Module`` holding the parts it trains (frozen parts
may ride along with ``requires_grad`` off) whose ``forward(batch, generator)`` returns the loss and
its named parts, plus ``make_batch(indices, step)`` that loads rows of its dataset. :func:`train` then
runs AdamW (no weight decay on 1-D parameters) with linear warm-up and then cosine decay or a constant
rate, optional bf16 autocast, gradient clipping, a tqdm bar, CSV and TensorBoard logs, and a
``state.pt`` checkpoint every ``checkpoint_every`` steps from which a rerun continues exactly (same
batches, same noise).

Under torchrun the objective is wrapped in ``DistributedDataParallel`` (gradients averaged across
replicas), or with ``sharding="fsdp"`` sharded by FSDP2 (:mod:`model.training.sharding`); each
replica draws a disjoint slice of every global batch.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from model.training import sharding as fsdp
from model.training.distributed import DistributedContext, barrier, mean_across_replicas
from model.training.schedule import LR_SCHEDULES, SHARDINGS

STATE_FILE = "state.pt"
METRICS_FILE = "metrics.csv"


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one phase. ``batch_size`` is per replica."""

    steps: int
    batch_size: int
    lr: float
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 0
    min_lr: float = 1e-6
    grad_clip: float = 1.0
    checkpoint_every: int = 200
    log_every: int = 10
    seed: int = 0
    lr_schedule: str = "cosine"  # "cosine" or "constant" (both after the linear warm-up)
    bf16: bool = False  # bf16 autocast around the objective's forward
    sharding: str = "ddp"  # under torchrun: "ddp" (replicated) or "fsdp" (FSDP2, the DiT sharded)

    def __post_init__(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {list(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.sharding not in SHARDINGS:
            raise ValueError(f"sharding must be one of {list(SHARDINGS)}, got {self.sharding!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be at least 1, got {self.steps}")


class Objective(nn.Module):
    """A phase's trainable module. Subclasses define ``dataset_size``, ``make_batch`` and ``forward``."""

    dataset_size: int

    def make_batch(self, indices: np.ndarray, step: int) -> dict[str, torch.Tensor]:
        """Rows ``indices`` of the dataset as CPU tensors; any randomness is seeded by (rows, step)."""
        raise NotImplementedError

    def forward(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def on_train_start(self) -> None:
        """Put frozen parts in eval mode (called after ``.train()``)."""


def batch_indices(
    dataset_size: int, step: int, batch_size: int, context: DistributedContext, seed: int
) -> np.ndarray:
    """This replica's dataset rows for ``step``: epochs are seeded permutations, cut into global batches.

    The global batch of a step is ``batch_size * world_size`` consecutive positions of the epoch
    stream; replica r takes every world_size-th of them starting at r, so replicas never share rows.
    """
    global_batch = batch_size * context.world_size
    start = step * global_batch
    positions = np.arange(start, start + global_batch)[context.rank :: context.world_size]
    epochs = positions // dataset_size
    out = np.empty(len(positions), dtype=np.int64)
    for epoch in np.unique(epochs):
        order = np.random.default_rng([seed, int(epoch)]).permutation(dataset_size)
        mask = epochs == epoch
        out[mask] = order[positions[mask] % dataset_size]
    return out


def parameter_groups(module: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: weight decay on matrices and kernels, none on biases, norms and other 1-D tensors."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for parameter in module.parameters():
        if not parameter.requires_grad:
            continue
        (decay if parameter.dim() > 1 else no_decay).append(parameter)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


def warmup_cosine(config: TrainConfig):
    """LR multiplier: linear warm-up to 1, then cosine down to ``min_lr / lr`` at the last step
    (``lr_schedule="cosine"``), or 1 to the end (``"constant"``)."""
    floor = config.min_lr / config.lr

    def factor(step: int) -> float:
        if config.warmup_steps and step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        if config.lr_schedule == "constant":
            return 1.0
        span = max(config.steps - config.warmup_steps, 1)
        progress = min(max(step - config.warmup_steps, 0) / span, 1.0)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


class MetricsLog:
    """CSV (always) and TensorBoard (when importable) scalars, written by the main replica only."""

    def __init__(self, run_dir: Path, enabled: bool) -> None:
        self.enabled = enabled
        self.path = run_dir / METRICS_FILE
        self._writer = None
        if enabled:
            try:  # imported here: tensorboard is an optional dependency
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:  # tensorboard is optional; the CSV is the record
                self._writer = None

    def write(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        row = {"step": step, **values}
        new = not self.path.exists()
        with self.path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(key, value, step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def _truncate_csv(path: Path, step: int) -> None:
    """Drop logged rows past ``step`` (a resumed run rewrites them)."""
    if not path.exists():
        return
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return
    kept = [row for row in rows if int(row["step"]) <= step]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(kept)


def train(
    objective: Objective,
    config: TrainConfig,
    run_dir: str | Path,
    context: DistributedContext,
    resume: bool = True,
    progress: bool = True,
    description: str = "train",
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Run (or continue) ``config.steps`` optimisation steps of ``objective``; returns a summary.

    ``run_dir/state.pt`` holds the objective, optimiser, schedule and step; with ``resume`` an
    existing one is continued, otherwise it is overwritten. ``stop_after``: save and return once
    that step is reached (a time-boxed run; rerun to continue). Under DDP the summary carries every
    replica's parameter checksum (``replica_checksums``; they must be equal), its own last loss and
    the trainable elements it holds (``replica_parameters``: all of them under DDP, a shard under
    FSDP). Under FSDP the objective stays sharded afterwards: read its weights with
    :func:`model.training.sharding.gathered_state`.
    """
    run_dir = Path(run_dir)
    if context.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
    barrier(context)
    objective.to(context.device)
    sharded = context.enabled and config.sharding == "fsdp"
    model: nn.Module = objective
    if sharded:
        fsdp.shard(objective, context)  # before the optimiser: it must hold the shards
    elif context.enabled:
        device_ids = [context.device.index] if context.device.type == "cuda" else None
        model = DistributedDataParallel(objective, device_ids=device_ids)
    optimizer = torch.optim.AdamW(
        parameter_groups(objective, config.weight_decay), lr=config.lr, betas=config.betas
    )
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(config))
    start_step = 0
    state_path = run_dir / STATE_FILE
    if resume and state_path.is_file():
        location = context.device if not sharded else torch.device("cpu")
        state = torch.load(state_path, map_location=location, weights_only=False)
        if state["config"]["steps"] != config.steps or state["config"]["batch_size"] != config.batch_size:
            raise ValueError(
                f"{state_path}: was started with steps={state['config']['steps']}, "
                f"batch_size={state['config']['batch_size']}; rerun with those, or without --resume"
            )
        if sharded:
            fsdp.load_full_state(objective, optimizer, state["objective"], state["optimizer"])
        else:
            objective.load_state_dict(state["objective"])
            optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        start_step = int(state["step"])
    elif context.is_main and (run_dir / METRICS_FILE).exists():
        (run_dir / METRICS_FILE).unlink()
    if context.is_main:
        _truncate_csv(run_dir / METRICS_FILE, start_step)
    log = MetricsLog(run_dir, context.is_main)
    trainable = [p for p in objective.parameters() if p.requires_grad]
    bar = tqdm(
        total=config.steps, initial=start_step, desc=description, disable=not (progress and context.is_main)
    )
    objective.train()
    objective.on_train_start()
    window: dict[str, list[float]] = {}
    started = time.perf_counter()
    last_values: dict[str, float] = {}
    last_step = config.steps if stop_after is None else min(config.steps, stop_after)
    local_loss = float("nan")
    for step in range(start_step, last_step):
        indices = batch_indices(objective.dataset_size, step, config.batch_size, context, config.seed)
        batch = {key: value.to(context.device) for key, value in objective.make_batch(indices, step).items()}
        step_seed = config.seed * 1_000_003 + step * 131 + context.rank
        torch.manual_seed(step_seed)  # dropout & co. draw from the global RNG: seeded per step for resume
        generator = torch.Generator().manual_seed(step_seed)
        with torch.autocast(context.device.type, dtype=torch.bfloat16, enabled=config.bf16):
            loss, parts = model(batch, generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = fsdp.full_tensor(torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip))
        optimizer.step()
        schedule.step()
        for key, value in {"loss": loss, **parts, "grad_norm": grad_norm}.items():
            window.setdefault(key, []).append(float(value.detach()))
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            values = {key: float(np.mean(v)) for key, v in window.items()}
            local_loss = values["loss"]
            values = mean_across_replicas(values, context)
            values["lr"] = float(schedule.get_last_lr()[0])
            log.write(done, values)
            bar.set_postfix(loss=f"{values['loss']:.4f}")
            last_values = values
            window = {}
        bar.update(1)
        if done % config.checkpoint_every == 0 or done == last_step:
            if sharded:  # every replica takes part in gathering the full state
                states = fsdp.full_state(objective, optimizer)
            else:
                states = (objective.state_dict(), optimizer.state_dict())
            if context.is_main:
                _save_state(state_path, *states, schedule, done, config)
            barrier(context)
    bar.close()
    log.close()
    return {
        "steps": config.steps,
        "reached": max(last_step, start_step),
        "resumed_from": start_step,
        "seconds": time.perf_counter() - started,
        "final": last_values,
        "sharding": config.sharding if context.enabled else "none",
        "bf16": config.bf16,
        "replica_checksums": replica_checksums(objective, context),
        "replica_last_loss": gather_floats(local_loss, context),
        "replica_parameters": gather_floats(float(fsdp.local_numel(objective)), context),
    }


def parameter_checksum(module: nn.Module) -> float:
    """A float64 fingerprint of all trainable parameters (sum of weighted sums); sharded parameters
    are gathered first (every replica must call it)."""
    total = 0.0
    for index, shard in enumerate(p for p in module.parameters() if p.requires_grad):
        parameter = fsdp.full_tensor(shard.detach())
        weights = torch.arange(1, parameter.numel() + 1, dtype=torch.float64, device=parameter.device)
        total += float((parameter.detach().double().flatten() * weights).sum()) * (index + 1)
    return total


def gather_floats(value: float, context: DistributedContext) -> list[float]:
    """Every replica's ``value``, in rank order (a one-element list in a single process)."""
    if not context.enabled:
        return [value]
    device = context.device if context.device.type == "cuda" else torch.device("cpu")
    mine = torch.tensor([value], dtype=torch.float64, device=device)
    gathered = [torch.zeros_like(mine) for _ in range(context.world_size)]
    dist.all_gather(gathered, mine)
    return [float(t.item()) for t in gathered]


def replica_checksums(module: nn.Module, context: DistributedContext) -> list[float]:
    """:func:`parameter_checksum` of every replica, in rank order."""
    return gather_floats(parameter_checksum(module), context)


def _save_state(
    path: Path, objective_state: dict, optimizer_state: dict, schedule, step: int, config: TrainConfig
) -> None:
    state = {
        "objective": objective_state,
        "optimizer": optimizer_state,
        "schedule": schedule.state_dict(),
        "step": step,
        "config": asdict(config),
    }
    temporary = path.with_suffix(".tmp")
    torch.save(state, temporary)
    temporary.replace(path)

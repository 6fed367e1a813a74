"""TorchScript graphs of the plan path's encoders and planner, one per batch size.

Why: eager PyTorch takes Python's GIL for every op (about 1000 per plan forward). In the service,
two /plan worker threads and the event loop (HTTP parsing, JSON) then queue behind each other for it
on every op. A traced graph runs in C++ and holds the GIL once per call, so the workers run side by
side: where several threads plan beside a busy event loop, tracing lowers both the median and the
tail latency (the measurements are in the documentation).

The graphs are ``torch.jit.trace`` + ``torch.jit.freeze`` of the eager modules, so they compute
exactly what eager computes (tested bit for bit); autocast casts are recorded at trace time. They
hold the weights and precision of the moment they were traced: the owner drops them when either
changes (:meth:`WorldDrive.set_autocast`, ``train()``).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import fields

import torch
from torch import nn

from model.planner import PlannerOutput

_PLANNER_FIELDS = tuple(f.name for f in fields(PlannerOutput))


class _Stage(nn.Module):
    """``owner.<method>`` as a module to trace; the owner is registered so its weights are parameters
    (which ``freeze`` then folds in), not stray constants."""

    def __init__(self, owner: nn.Module, method: str) -> None:
        super().__init__()
        self.owner = owner
        self.method = method
        # Set directly: .eval() would reach the owner's VAE, whose train() drops its caches.
        self.training = False

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        out = getattr(self.owner, self.method)(*inputs)
        if isinstance(out, PlannerOutput):
            return tuple(getattr(out, name) for name in _PLANNER_FIELDS)
        return out


def _trace(module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
    # The JIT's own autocast pass stays off while tracing: the eager autocast casts are what is recorded.
    torch._C._jit_set_autocast_mode(False)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = torch.jit.trace(module, inputs, check_trace=False)
            return torch.jit.freeze(traced)
    finally:
        torch._C._jit_set_autocast_mode(True)


class PlanGraphs:
    """Traced ``encode`` (frames -> adapted latents) and ``plan`` (adapted, ego -> PlannerOutput)."""

    def __init__(self, owner: nn.Module, encode: str, plan: str) -> None:
        """``owner.<encode>(frames)`` and ``owner.<plan>(adapted, ego_status)`` are the eager stages."""
        if owner.training:
            raise ValueError("trace the plan graphs in eval mode")
        self._encoders = _Stage(owner, encode)
        self._planner = _Stage(owner, plan)
        self._encode_graphs: dict[int, torch.jit.ScriptModule] = {}
        self._plan_graphs: dict[int, torch.jit.ScriptModule] = {}

    @property
    def batch_sizes(self) -> list[int]:
        return sorted(self._encode_graphs)

    def trace(self, frames: torch.Tensor, ego_status: torch.Tensor) -> None:
        """Trace both stages for ``frames.shape[0]`` rows (run the eager path once first, so its caches
        of weight-only values are filled and become constants of the graph)."""
        batch = int(frames.shape[0])
        with torch.no_grad():
            adapted = self._encoders(frames)
            self._planner(adapted, ego_status)
            self._encode_graphs[batch] = _trace(self._encoders, (frames,))
            self._plan_graphs[batch] = _trace(self._planner, (adapted, ego_status))

    def trace_batch_sizes(self, sizes: Iterable[int], frame_shape: tuple[int, ...], ego_dim: int) -> None:
        """Trace every batch size in ``sizes`` on zero inputs of ``frame_shape`` (per row)."""
        for size in sizes:
            self.trace(torch.zeros(size, *frame_shape), torch.zeros(size, ego_dim))

    def covers(self, batch: int) -> bool:
        """Whether a graph was traced for ``batch`` rows."""
        return batch in self._encode_graphs

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Adapted history latents, from the graph of this batch size (see :meth:`covers`)."""
        return self._encode_graphs[int(frames.shape[0])](frames)

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        """The planner's output, from the graph of this batch size (see :meth:`covers`)."""
        return PlannerOutput(*self._plan_graphs[int(adapted.shape[0])](adapted, ego_status))

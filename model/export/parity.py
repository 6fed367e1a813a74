"""Parity of a plan runtime with eager PyTorch: the same candidates, rewards and selection.

The reference is ``WorldDrive.plan`` run eagerly (no TorchScript graphs, no runtime) at the
precision the runtime runs at: fp32 for the exported graphs, the model's own precision for
``torch`` / ``torchscript``, and at the same batch size (under bf16 eager itself differs between
batch sizes by more than the tolerances: 4e-3 m and 2e-2 in reward between batch 1 and 4 on the
shipped checkpoint). Per scene, a runtime agrees when

- every candidate trajectory is within ``TRAJECTORY_TOLERANCE_M`` (1e-3 m) of the reference's, pose
  by pose (a different top-k anchor or order is a difference of metres, so this also says "the
  same candidates in the same order"),
- every reward is within ``REWARD_TOLERANCE`` (1e-3),
- and ``selected`` is the same.

A runtime passes when at least ``MIN_AGREEMENT`` (99 %) of the scenes agree; every disagreement is
listed with its numbers. The scenes are the procedural benchmark's test split (``model.data``), so the
check sees driving images, not noise. Fp32 graph runtimes differ from eager by float rounding only, so
a failure means a broken export or kernel: such a runtime must not serve.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from model.data.generate import make_sample
from model.export.stages import fp32
from model.worlddrive import PlanOutput, PlanStages, WorldDrive

TRAJECTORY_TOLERANCE_M = 1e-3
REWARD_TOLERANCE = 1e-3
MIN_AGREEMENT = 0.99
PARITY_SPLIT = "test"


def scene_inputs(
    model: WorldDrive, count: int, start: int = 0, split: str = PARITY_SPLIT
) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames (N, 4, 3, H, W) and ego status (N, 8) of benchmark scenes ``start .. start + count - 1``,
    prepared as the service prepares a request."""
    height, width = model.planner_image_size
    frames, egos = [], []
    for index in range(start, start + count):
        sample = make_sample(split, index)
        frames.append(model.prepare_frames(list(sample.history_frames(height, width)), (height, width)))
        egos.append(sample.ego_status.to_vector())
    return torch.stack(frames), torch.from_numpy(np.stack(egos).astype(np.float32))


def reference_inputs(model: WorldDrive, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``count`` test scenes: the inputs of the start-up check."""
    return scene_inputs(model, max(1, count))


@contextlib.contextmanager
def _eager(model: WorldDrive, precision: str) -> Iterator[None]:
    runtime, graphs = model.plan_runtime, model.plan_graphs
    model.plan_runtime, model.plan_graphs = None, None
    try:
        with fp32(model) if precision == "fp32" else contextlib.nullcontext():
            yield
    finally:
        model.plan_runtime, model.plan_graphs = runtime, graphs


def _plan_in_batches(
    model: WorldDrive, frames: torch.Tensor, ego: torch.Tensor, k: int, batch: int
) -> list[PlanOutput]:
    return [model.plan(frames[i : i + batch], ego[i : i + batch], k=k) for i in range(0, len(frames), batch)]


def _cat(outputs: Sequence[PlanOutput]) -> dict[str, torch.Tensor]:
    return {
        "trajectories": torch.cat([o.trajectories for o in outputs]),
        "rewards": torch.cat([o.rewards for o in outputs]),
        "selected": torch.cat([o.selected for o in outputs]),
    }


@dataclass
class ParityReport:
    """The comparison of one runtime with eager PyTorch over ``scenes`` scenes."""

    runtime: str
    precision: str
    scenes: int
    batch_sizes: list[int]
    max_trajectory_diff_m: float
    max_reward_diff: float
    agreement: float  # fraction of scenes that agree (see the module docstring)
    selected_agreement: float  # fraction with the same ``selected``
    disagreements: list[dict[str, Any]] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return self.agreement >= MIN_AGREEMENT

    def reason(self) -> str:
        """Why it failed (or a one-line pass)."""
        verdict = "passed" if self.passed else "failed"
        return (
            f"parity {verdict}: {self.agreement:.1%} of {self.scenes} scenes agree "
            f"(need {MIN_AGREEMENT:.0%}); max trajectory diff {self.max_trajectory_diff_m:.2e} m, "
            f"max reward diff {self.max_reward_diff:.2e}"
        )

    def summary(self) -> dict[str, Any]:
        return {
            "runtime": self.runtime,
            "precision": self.precision,
            "scenes": self.scenes,
            "batch_sizes": self.batch_sizes,
            "passed": self.passed,
            "agreement": self.agreement,
            "selected_agreement": self.selected_agreement,
            "max_trajectory_diff_m": self.max_trajectory_diff_m,
            "max_reward_diff": self.max_reward_diff,
            "disagreements": self.disagreements,
        }


def check_parity(
    model: WorldDrive,
    runtime: PlanStages,
    frames: torch.Tensor,
    ego: torch.Tensor,
    k: int,
    batch_sizes: Sequence[int] | None = None,
    scene_ids: Sequence[int] | None = None,
) -> ParityReport:
    """Plan ``frames`` / ``ego`` with ``runtime`` and eagerly, ``k`` candidates, at each batch size in
    ``batch_sizes`` (default: 1 and all scenes at once), and compare (the module's rule). A scene
    agrees only if it agrees at every batch size."""
    count = len(frames)
    sizes = sorted(set(batch_sizes or (1, count)))
    precision = str(getattr(runtime, "precision", "fp32"))
    ids = list(scene_ids) if scene_ids is not None else list(range(count))
    with _eager(model, precision):  # one reference per batch size: the same batches as the runtime's
        references = {size: _cat(_plan_in_batches(model, frames, ego, k, size)) for size in sizes}
    reference = references[max(sizes)]
    previous = model.plan_runtime
    trajectory_diff = torch.zeros(count)
    reward_diff = torch.zeros(count)
    same_selected = torch.ones(count, dtype=torch.bool)
    eager_selected = reference["selected"].clone()
    candidate_selected = reference["selected"].clone()
    try:
        model.plan_runtime = runtime
        for size in sizes:
            out, expected = _cat(_plan_in_batches(model, frames, ego, k, size)), references[size]
            diff = (out["trajectories"] - expected["trajectories"]).abs().flatten(1).amax(dim=1)
            trajectory_diff = torch.maximum(trajectory_diff, diff)
            reward_diff = torch.maximum(reward_diff, (out["rewards"] - expected["rewards"]).abs().amax(dim=1))
            differs = out["selected"] != expected["selected"]
            candidate_selected = torch.where(differs, out["selected"], candidate_selected)
            eager_selected = torch.where(differs, expected["selected"], eager_selected)
            same_selected &= ~differs
    finally:
        model.plan_runtime = previous
    agrees = (trajectory_diff <= TRAJECTORY_TOLERANCE_M) & (reward_diff <= REWARD_TOLERANCE) & same_selected
    disagreements = []
    for row in torch.nonzero(~agrees).flatten().tolist():
        rewards = reference["rewards"][row]
        ranked = rewards.sort(descending=True).values
        disagreements.append(
            {
                "scene": ids[row],
                "trajectory_diff_m": float(trajectory_diff[row]),
                "reward_diff": float(reward_diff[row]),
                "selected_eager": int(eager_selected[row]),
                "selected_runtime": int(candidate_selected[row]),
                # How close the eager choice was: a near tie flips on rounding alone.
                "eager_reward_gap": float(ranked[0] - ranked[1]) if len(ranked) > 1 else None,
            }
        )
    return ParityReport(
        runtime=str(getattr(runtime, "name", type(runtime).__name__)),
        precision=precision,
        scenes=count,
        batch_sizes=sizes,
        max_trajectory_diff_m=float(trajectory_diff.max()),
        max_reward_diff=float(reward_diff.max()),
        agreement=float(agrees.float().mean()),
        selected_agreement=float(same_selected.float().mean()),
        disagreements=disagreements,
    )

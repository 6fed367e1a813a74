"""``worlddrive eval open-loop``: nuScenes-style open-loop L2 and collision rate of planners.

The metric is ``model.evaluation.nuscenes.open_loop_metrics`` (SparseDrive's ``planning_eval.py``):
the ST-P3 / VAD averaging, i.e. the value at T is the mean of the per-step values up to T (1 s = steps
1-2, 2 s = 1-4, 3 s = 1-6) and "avg" the mean of the three; collisions count only where the logged
ego does not collide; boxes of the ego frame (x forward, y left) rotated into the LiDAR-style frame
(``frame="ego"``). WorldDrive's paper table is read as this protocol (SparseDrive's code, which the
reference notes give; the authors released no nuScenes code).

Per sample the ground truth is the first 6 poses (0.5 .. 3 s) of the expert trajectory and the boxes
(centre, length, width, yaw) of the agents observed at those times, in the current ego frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from model.data.agents import time_index
from model.data.sample import AgentInput, DrivingSample
from model.evaluation.baselines import ConstantVelocityPlanner, ExpertPlanner
from model.evaluation.nuscenes import NUM_STEPS, open_loop_metrics

PlanFunction = Callable[[list[AgentInput], list[DrivingSample]], np.ndarray]


def ground_truth(sample: DrivingSample) -> tuple[np.ndarray, list[np.ndarray]]:
    """(6, 2) logged ego positions at 0.5 .. 3 s and, per step, (K, 5) boxes x, y, length, width, yaw."""
    gt = np.asarray(sample.expert_trajectory[:NUM_STEPS, :2], dtype=np.float64)
    agents = sample.agents
    boxes = []
    for step in range(NUM_STEPS):
        index = time_index(0.5 * (step + 1))
        if len(agents) == 0:
            boxes.append(np.zeros((0, 5)))
            continue
        seen = np.ones(len(agents), dtype=bool) if agents.valid is None else agents.valid[:, index]
        poses = agents.poses[seen, index]
        sizes = agents.sizes[seen]
        boxes.append(np.c_[poses[:, :2], sizes[:, 0], sizes[:, 1], poses[:, 2]])
    return gt, boxes


def evaluate_open_loop(
    planners: dict[str, PlanFunction], samples: Sequence[DrivingSample], batch_size: int = 16
) -> dict[str, dict]:
    """Per planner: ``open_loop_metrics`` (L2 m, collision rate %) and the planning time."""
    truth = [ground_truth(s) for s in samples]
    gt = np.stack([t[0] for t in truth])
    boxes = [t[1] for t in truth]
    out: dict[str, dict] = {}
    for name, plan in planners.items():
        started = time.perf_counter()
        predictions = []
        for start in range(0, len(samples), batch_size):
            chunk = list(samples[start : start + batch_size])
            predictions.append(np.asarray(plan([s.agent_input() for s in chunk], chunk))[:, :NUM_STEPS, :2])
        metrics = open_loop_metrics(np.concatenate(predictions), gt, gt_boxes=boxes, frame="ego")
        out[name] = {**metrics, "plan_seconds": time.perf_counter() - started}
    return out


def baseline_functions() -> dict[str, PlanFunction]:
    """The logged plan (L2 0: a check of the pipeline) and constant velocity."""
    expert, constant = ExpertPlanner(), ConstantVelocityPlanner()
    return {
        "expert": lambda inputs, samples: expert.plan_batch(inputs, samples),
        "constant_velocity": lambda inputs, samples: constant.plan_batch(inputs, None),
    }


def format_open_loop(results: dict[str, dict], title: str) -> str:
    header = f"{'Planner':<28}" + "".join(
        f"{c:>8}" for c in ("L2 1s", "2s", "3s", "avg", "Col 1s", "2s", "3s", "avg")
    )
    lines = [title, header, "-" * len(header)]
    for name, r in results.items():
        l2, col = r["l2"], r["collision_rate"]
        cells = [l2[k] for k in ("1s", "2s", "3s", "avg")] + [col[k] for k in ("1s", "2s", "3s", "avg")]
        lines.append(f"{name:<28}" + "".join(f"{v:>8.2f}" for v in cells))
    lines.append("L2 in m, collision rate in %; ST-P3/VAD averaging (mean over the steps up to each horizon)")
    return "\n".join(lines)

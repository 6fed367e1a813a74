"""Planners behind one small interface (NAVSIM's AbstractAgent: AgentInput -> Trajectory).

A planner returns an (8, 3) trajectory for an ``AgentInput``. Privileged baselines (the expert log
and the vocabulary oracle) set ``requires_scene`` and also receive the ``DrivingSample``; the
evaluation passes it only to them. The trained model implements the same interface.
"""

from __future__ import annotations

import zlib
from abc import ABC, abstractmethod

import numpy as np

from model.data.sample import POSE_TIMES_S, AgentInput, DrivingSample
from model.evaluation.pdm import PDMScorer
from model.types import NUM_POSES


class Planner(ABC):
    """AgentInput -> (8, 3) trajectory of (x, y, heading) at 0.5 .. 4 s in the ego frame."""

    name: str = "planner"
    requires_scene: bool = False

    @abstractmethod
    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray: ...

    def plan_batch(self, inputs: list[AgentInput], samples: list[DrivingSample] | None = None) -> np.ndarray:
        """(B, 8, 3) plans; override for batched models."""
        rows: list[DrivingSample | None] = list(samples) if samples is not None else [None] * len(inputs)
        return np.stack([self.plan(i, s) for i, s in zip(inputs, rows, strict=True)])

    def plan_previous_batch(
        self, inputs: list[AgentInput], samples: list[DrivingSample] | None = None
    ) -> np.ndarray | None:
        """(B, 8, 3) plans at the previous frame (``DrivingSample.previous_agent_input``), for NAVSIM
        v2's extended comfort; None where the planner cannot plan there (a privileged planner needs
        a scene, and there is none at t = -0.5 s)."""
        if self.requires_scene:
            return None
        return self.plan_batch(inputs, None)


class ExpertPlanner(Planner):
    """The logged expert (IDM) future: NAVSIM's human agent."""

    name = "expert"
    requires_scene = True

    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray:
        if sample is None:
            raise ValueError("the expert planner needs the sample")
        return sample.expert_trajectory.copy()

    def plan_previous_batch(self, inputs, samples=None) -> np.ndarray | None:
        """The logged plan of the previous frame (the log is consistent with itself)."""
        if samples is None:
            return None
        return np.stack([sample.previous_expert_trajectory() for sample in samples])


class ConstantVelocityPlanner(Planner):
    """NAVSIM's ConstantVelocityAgent: keep the current velocity and heading."""

    name = "constant_velocity"

    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray:
        vx, vy = agent_input.ego_status.velocity
        t = np.asarray(POSE_TIMES_S)
        return np.stack([vx * t, vy * t, np.zeros(NUM_POSES)], -1)


class StandStillPlanner(Planner):
    """Stay at the current pose."""

    name = "stand_still"

    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray:
        return np.zeros((NUM_POSES, 3))


class RandomAnchorPlanner(Planner):
    """A vocabulary anchor drawn at random (deterministically per sample token)."""

    name = "random_anchor"

    def __init__(self, anchors: np.ndarray, seed: int = 0) -> None:
        self.anchors = np.asarray(anchors, dtype=np.float64)
        self.seed = seed

    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray:
        rng = np.random.default_rng([self.seed, zlib.crc32(agent_input.token.encode())])
        return self.anchors[rng.integers(len(self.anchors))].copy()


class OracleAnchorPlanner(Planner):
    """The anchor with the best true PDMS (or EPDMS, with a scorer computing it) for the sample: the
    ceiling of anchor-only planning."""

    name = "vocabulary_oracle"
    requires_scene = True

    def __init__(self, anchors: np.ndarray, scorer: PDMScorer | None = None) -> None:
        self.anchors = np.asarray(anchors, dtype=np.float64)
        self.scorer = scorer or PDMScorer()

    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray:
        if sample is None:
            raise ValueError("the oracle planner needs the sample")
        result = self.scorer.score(self.anchors, sample.scorer_context())
        score = result.pdms if result.extended is None else result.extended.epdms
        best = int(np.lexsort((result.progress, score))[-1])
        return self.anchors[best].copy()


def baseline_planners(anchors: np.ndarray, scorer: PDMScorer | None = None) -> list[Planner]:
    """The benchmark's baselines, in table order."""
    return [
        ExpertPlanner(),
        ConstantVelocityPlanner(),
        StandStillPlanner(),
        RandomAnchorPlanner(anchors),
        OracleAnchorPlanner(anchors, scorer),
    ]

"""EPDMS evaluation (NAVSIM v2): planners on benchmark samples, one- or two-stage, log or reactive.

For each sample a planner plans at the current frame and, for extended comfort (EC), at the previous
frame (``DrivingSample.previous_agent_input``, 0.5 s earlier); the scorer (``PDMScorer`` with
``EPDMS_CONFIG``, or ``REACTIVE_EPDMS_CONFIG`` for reactive IDM traffic) scores the plan against the
scene with the human-penalty filter. With ``two_stage`` (samples that carry follow-ups: the hard
split) the planner also plans in every stage-2 follow-up scene; the follow-ups are weighted by a
Gaussian kernel exp(-d^2 / (2 * 0.1)) of the distance d between the stage-1 plan's endpoint (4 s)
and each follow-up's start, normalised, and every sub-score and EPDMS is stage 1 x the weighted
stage-2 mean (NAVSIM's two-stage aggregation). EC is not evaluated in stage 2 (1 there) nor for
planners that cannot plan at the previous frame (privileged planners other than the expert log).

``score_epdms`` is the per-sample entry point for planners outside the ``Planner`` interface;
``BatchPlanner`` wraps any ``list[AgentInput] -> (B, 8, 3)`` function (a trained model) as one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from model.data.sample import AgentInput, DrivingSample
from model.evaluation.baselines import Planner, baseline_planners
from model.evaluation.pdm import EPDMS_CONFIG, EPDMS_METRIC_NAMES, REACTIVE_EPDMS_CONFIG, PDMScorer
from model.evaluation.runner import PlannerReport
from model.types import validate_trajectory

EPDMS_COLUMNS = (
    ("nc", "NC"),
    ("dac", "DAC"),
    ("ddc", "DDC"),
    ("tlc", "TLC"),
    ("ep", "EP"),
    ("ttc", "TTC"),
    ("lk", "LK"),
    ("hc", "HC"),
    ("ec", "EC"),
    ("epdms", "EPDMS"),
    ("pdms", "PDMS"),
)
STAGE_TWO_KERNEL_VARIANCE = 0.1


class BatchPlanner(Planner):
    """A planner from a function of AgentInputs (current, previous-frame and follow-up inputs alike:
    each yields its own history frames via ``camera_frames`` and its own ``ego_status``)."""

    def __init__(self, name: str, plan_inputs: Callable[[list[AgentInput]], np.ndarray]) -> None:
        self.name = name
        self._plan_inputs = plan_inputs

    def plan(self, agent_input: AgentInput, sample: DrivingSample | None = None) -> np.ndarray:
        return np.asarray(self._plan_inputs([agent_input]))[0]

    def plan_batch(self, inputs: list[AgentInput], samples: list[DrivingSample] | None = None) -> np.ndarray:
        return np.asarray(self._plan_inputs(inputs), dtype=np.float64)


def epdms_scorer(reactive: bool = False) -> PDMScorer:
    """The EPDMS scorer, with reactive IDM traffic or log replay."""
    return PDMScorer(REACTIVE_EPDMS_CONFIG if reactive else EPDMS_CONFIG)


def epdms_mode(split: str, metric: str, traffic: str | None, stages: int | None) -> tuple[str, int]:
    """The (traffic, stages) a ``--split/--metric/--traffic/--stages`` choice means: reactive traffic
    and two stages by default on the hard split with EPDMS, log replay and one stage otherwise.
    Raises ValueError (a message for the command line) for combinations that cannot be scored."""
    hard = split == "hard"
    resolved_traffic = traffic or ("reactive" if hard and metric == "epdms" else "log")
    resolved_stages = stages or (2 if hard and metric == "epdms" else 1)
    if metric == "pdms" and (traffic == "reactive" or stages == 2):
        raise ValueError("--traffic reactive and --stages 2 need --metric epdms")
    if not hard and (resolved_traffic == "reactive" or resolved_stages == 2):
        raise ValueError("--traffic reactive and --stages 2 need --split hard")
    return resolved_traffic, resolved_stages


def evaluate_baselines_epdms(
    anchors: np.ndarray, samples: list[DrivingSample], reactive: bool = False, two_stage: bool = False
) -> list[EPDMSReport]:
    """EPDMS reports of the benchmark's baseline planners (the oracle ranks anchors by EPDMS)."""
    planners = baseline_planners(anchors, epdms_scorer(reactive))
    return evaluate_epdms(planners, samples, reactive=reactive, two_stage=two_stage)


def stage_two_weights(endpoint: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Normalised Gaussian weights exp(-d^2 / (2 * 0.1)) of the follow-ups' (K, 2) start points."""
    d2 = ((np.asarray(starts)[:, :2] - np.asarray(endpoint)[:2]) ** 2).sum(-1)
    logits = -d2 / (2 * STAGE_TWO_KERNEL_VARIANCE)
    weights = np.exp(logits - logits.max())  # stable when every start is far away
    return weights / weights.sum()


def _one_stage(sample, plan, previous_plan, scorer) -> dict[str, float]:
    result = scorer.score(plan, sample.scorer_context(), previous_trajectories=previous_plan)
    return {**result.epdms_row(0), "pdms": float(result.pdms[0])}


def score_epdms(
    sample: DrivingSample,
    plan: np.ndarray,
    previous_plan: np.ndarray | None = None,
    follow_up_plans: list[np.ndarray] | None = None,
    reactive: bool = False,
    scorer: PDMScorer | None = None,
) -> dict[str, float]:
    """EPDMS, its sub-scores and v1 PDMS of one (8, 3) ``plan`` on ``sample`` (fractions).

    ``previous_plan``: the planner's plan for ``sample.previous_agent_input()`` (EC; None: EC = 1).
    ``follow_up_plans``: its plans for each ``sample.follow_ups[j][1].agent_input()``, for the
    two-stage score; the row then also holds ``stage1_epdms`` and ``stage2_epdms``.
    """
    scorer = scorer or epdms_scorer(reactive)
    row = _one_stage(sample, plan, previous_plan, scorer)
    if follow_up_plans is None:
        return row
    if len(follow_up_plans) != len(sample.follow_ups) or not sample.follow_ups:
        raise ValueError(f"expected {len(sample.follow_ups)} follow-up plans, got {len(follow_up_plans)}")
    starts = np.stack([start for start, _ in sample.follow_ups])
    weights = stage_two_weights(np.asarray(plan)[-1], starts)
    stage_two = [
        _one_stage(follow_up, p, None, scorer)
        for (_, follow_up), p in zip(sample.follow_ups, follow_up_plans, strict=True)
    ]
    combined = {
        key: row[key] * float(sum(w * r[key] for w, r in zip(weights, stage_two, strict=True))) for key in row
    }
    combined["stage1_epdms"] = row["epdms"]
    combined["stage2_epdms"] = float(sum(w * r["epdms"] for w, r in zip(weights, stage_two, strict=True)))
    return combined


@dataclass
class EPDMSReport(PlannerReport):
    """A ``PlannerReport`` whose rows hold the EPDMS columns."""

    def means(self) -> dict[str, float]:
        keys = [key for key, _ in EPDMS_COLUMNS] + [
            k for k in ("stage1_epdms", "stage2_epdms") if self.rows and k in self.rows[0]
        ]
        return {key: float(np.mean([row[key] for row in self.rows])) for key in keys}


def evaluate_epdms(
    planners: list[Planner],
    samples: list[DrivingSample],
    reactive: bool = False,
    two_stage: bool = False,
    batch_size: int = 32,
) -> list[EPDMSReport]:
    """EPDMS of every planner on every sample (module docstring); ``reactive`` and ``two_stage`` need
    samples of the hard split (others have no reactive data or follow-ups)."""
    if two_stage and any(not s.follow_ups for s in samples):
        raise ValueError("two-stage scoring needs samples with follow-up scenes (the hard split)")
    scorer = epdms_scorer(reactive)
    reports = []
    for planner in planners:
        report = EPDMSReport(planner.name)
        for start in range(0, len(samples), batch_size):
            chunk = samples[start : start + batch_size]
            scenes = chunk if planner.requires_scene else None
            t0 = time.perf_counter()
            plans = planner.plan_batch([s.agent_input() for s in chunk], scenes)
            previous = planner.plan_previous_batch([s.previous_agent_input() for s in chunk], scenes)
            follow_ups: list[list[np.ndarray]] | None = None
            if two_stage:
                flat = [f for s in chunk for _, f in s.follow_ups]
                flat_plans = planner.plan_batch(
                    [f.agent_input() for f in flat], flat if planner.requires_scene else None
                )
                counts = np.cumsum([0] + [len(s.follow_ups) for s in chunk])
                follow_ups = [list(flat_plans[a:b]) for a, b in zip(counts[:-1], counts[1:], strict=True)]
            report.plan_seconds += time.perf_counter() - t0
            t0 = time.perf_counter()
            for row, sample in enumerate(chunk):
                plan = validate_trajectory(plans[row], field=f"{planner.name}.trajectory")
                previous_plan = None
                if previous is not None:
                    previous_plan = validate_trajectory(
                        previous[row], field=f"{planner.name}.previous_trajectory"
                    )
                report.rows.append(
                    score_epdms(
                        sample,
                        plan,
                        previous_plan,
                        None if follow_ups is None else follow_ups[row],
                        scorer=scorer,
                    )
                )
            report.score_seconds += time.perf_counter() - t0
        reports.append(report)
    return reports


__all__ = [
    "BatchPlanner",
    "EPDMS_COLUMNS",
    "EPDMS_METRIC_NAMES",
    "EPDMSReport",
    "epdms_mode",
    "epdms_scorer",
    "evaluate_baselines_epdms",
    "evaluate_epdms",
    "score_epdms",
    "stage_two_weights",
]

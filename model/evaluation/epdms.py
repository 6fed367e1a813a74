"""EPDMS evaluation (NAVSIM v2): planners on benchmark samples, one- or two-stage, log or reactive.

The scorer follows ``pdm.NAVSIM_VERSION`` (``navsim_version`` names it for a metric). For each
sample a planner plans at the current frame and, for extended comfort (EC), at the previous frame
0.5 s earlier (the sample's ``previous_frame`` scene where it has one, the hard split; else
``DrivingSample.previous_agent_input``); the scorer (``PDMScorer`` with ``EPDMS_CONFIG``, or
``REACTIVE_EPDMS_CONFIG`` for reactive IDM traffic) scores the plan with the human-penalty filter.
EC compares the two plans' simulated states; a planner that cannot plan at the previous frame (a
privileged one without a scene there) gets no EC, and its weight drops out of EPDMS, as NAVSIM's
``compute_final_scores`` does for frames without a previous one.

Two-stage (samples with follow-ups: the hard split), as ``run_pdm_score.py`` and
``SceneAggregator`` (navsim main) aggregate the navhard mapping (current frame, previous frame,
pairs of follow-ups at 4 s and 3.5 s):

* the planner also plans in every follow-up scene of the current and of the previous frame;
* each frame's follow-ups are weighted by exp(-d^2 / (2 * 0.1)) of the distance d between that
  frame's plan endpoint (4 s) and each follow-up's start, normalised; uniform where the weights
  sum to about 0 (``calculate_pseudo_closed_loop_weights``);
* EC: the current and the previous frame share the EC between their two plans; each follow-up
  pair (the 4 s and 3.5 s scenes of one offset) shares the EC between its two plans;
* a group is its stage-1 row times the weighted mean of its follow-ups' rows, column by column;
  the sample's row is the mean of the current and the previous frame's groups
  (``calculate_individual_mapping_scores``); ``stage1_epdms`` / ``stage2_epdms`` are the two
  frames' mean stage-1 EPDMS and mean weighted stage-2 EPDMS.

``score_epdms`` is the per-sample entry point for planners outside the ``Planner`` interface;
``BatchPlanner`` wraps any ``list[AgentInput] -> (B, 8, 3)`` function (a trained model) as one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from model.data.sample import AgentInput, DrivingSample
from model.evaluation.baselines import Planner, baseline_planners
from model.evaluation.pdm import (
    EPDMS_CONFIG,
    EPDMS_METRIC_NAMES,
    NAVSIM_V1_VERSION,
    NAVSIM_VERSION,
    REACTIVE_EPDMS_CONFIG,
    PDMResult,
    PDMScorer,
    PDMScorerConfig,
    weighted_epdms,
)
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
TWO_STAGE_KEYS = ("stage1_epdms", "stage2_epdms", "current_group_epdms", "previous_group_epdms")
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


def navsim_version(metric: str) -> str:
    """The NAVSIM release and commit the ``metric`` ("pdms" or "epdms") scorer follows."""
    return NAVSIM_VERSION if metric == "epdms" else NAVSIM_V1_VERSION


def stage_two_weights(endpoint: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Weights exp(-d^2 / (2 * 0.1)) of the follow-ups' (K, 2) start points, normalised.

    ``SceneAggregator.calculate_pseudo_closed_loop_weights`` (navsim main): where the weights sum
    to about 0 (``np.isclose(sum, 0)``: every start more than about 1.9 m from the endpoint) or to
    NaN, every follow-up gets 1 / K.
    """
    d2 = ((np.asarray(starts)[:, :2] - np.asarray(endpoint)[:2]) ** 2).sum(-1)
    weights = np.exp(-d2 / (2 * STAGE_TWO_KERNEL_VARIANCE))
    total = weights.sum()
    if np.isclose(total, 0.0) or np.isnan(total):
        return np.full(len(weights), 1.0 / len(weights))
    return weights / total


def _row(result: PDMResult, config: PDMScorerConfig, ec: float | None = None) -> dict[str, float]:
    """EPDMS sub-scores and v1 PDMS of a one-plan result; ``ec`` replaces its EC (and EPDMS)."""
    row = {**result.epdms_row(0), "pdms": float(result.pdms[0])}
    if ec is not None:
        ext = result.extended_metrics()
        multiplicative = ext.nc * ext.dac * ext.ddc * ext.tlc
        row["ec"] = float(ec)
        row["epdms"] = float(
            weighted_epdms(config, multiplicative, ext.ep, ext.ttc, ext.lk, ext.hc, np.array([ec]))[0]
        )
    return row


def _score_pair(
    scene: DrivingSample,
    plan: np.ndarray,
    previous_scene: DrivingSample | None,
    previous_plan: np.ndarray | None,
    scorer: PDMScorer,
) -> tuple[dict[str, float], dict[str, float] | None]:
    """Rows of a frame and of its previous frame (None without a previous scene), sharing the EC
    of their two plans (``SceneAggregator._compute_two_frame_comfort``).

    The previous plan is simulated from the previous scene's ego velocity where there is a scene
    (the states its own scoring uses), else from the logged velocity 0.5 s earlier.
    """
    context = scene.scorer_context()
    if previous_plan is None:
        return _row(scorer.score(plan, context), scorer.config), None
    if previous_scene is not None:
        context = replace(context, previous_velocity=previous_scene.scorer_context().ego_velocity)
    current = _row(scorer.score(plan, context, previous_trajectories=previous_plan), scorer.config)
    if previous_scene is None:
        return current, None
    previous = scorer.score(previous_plan, previous_scene.scorer_context())
    return current, _row(previous, scorer.config, ec=current["ec"])


def _group(
    stage_one: dict[str, float], stage_two: list[dict[str, float]], weights: np.ndarray
) -> dict[str, float]:
    """The stage-1 row times the weighted mean of the stage-2 rows, per column; the weighted
    stage-2 EPDMS under ``stage2_epdms``."""
    mean = {key: float(sum(w * r[key] for w, r in zip(weights, stage_two, strict=True))) for key in stage_one}
    return {key: stage_one[key] * mean[key] for key in stage_one} | {"stage2_epdms": mean["epdms"]}


def score_epdms(
    sample: DrivingSample,
    plan: np.ndarray,
    previous_plan: np.ndarray | None = None,
    follow_up_plans: list[np.ndarray] | None = None,
    reactive: bool = False,
    scorer: PDMScorer | None = None,
    previous_follow_up_plans: list[np.ndarray] | None = None,
) -> dict[str, float]:
    """EPDMS, its sub-scores and v1 PDMS of one (8, 3) ``plan`` on ``sample`` (fractions).

    ``previous_plan``: the planner's plan at the previous frame (EC; None: EC not evaluated, its
    weight dropped). ``follow_up_plans``: its plans in each ``sample.follow_ups[j][1]``, for the
    two-stage score (module docstring); ``previous_follow_up_plans``: those in the previous frame's
    follow-ups (``sample.previous_frame.follow_ups``). Without a previous plan, previous frame or
    previous follow-up plans the previous frame's group is left out (the current group alone). The
    two-stage row also holds ``stage1_epdms``, ``stage2_epdms`` and each group's EPDMS
    (``current_group_epdms``, ``previous_group_epdms``).
    """
    scorer = scorer or epdms_scorer(reactive)
    if follow_up_plans is None:
        return _score_pair(sample, plan, sample.previous_frame, previous_plan, scorer)[0]
    if len(follow_up_plans) != len(sample.follow_ups) or not sample.follow_ups:
        raise ValueError(f"expected {len(sample.follow_ups)} follow-up plans, got {len(follow_up_plans)}")
    previous_scene = sample.previous_frame
    previous_plans: list[np.ndarray] = []
    if previous_plan is None or previous_follow_up_plans is None:
        previous_scene = None
    else:
        previous_plans = list(previous_follow_up_plans)
    if previous_scene is not None and len(previous_plans) != len(previous_scene.follow_ups):
        raise ValueError(
            f"expected {len(previous_scene.follow_ups)} previous follow-up plans, got {len(previous_plans)}"
        )
    current, previous = _score_pair(sample, plan, previous_scene, previous_plan, scorer)
    if previous_scene is None:
        stage_two = [
            _score_pair(scene, p, None, None, scorer)[0]
            for (_, scene), p in zip(sample.follow_ups, follow_up_plans, strict=True)
        ]
        previous_stage_two: list[dict[str, float]] = []
    else:
        pairs = [
            _score_pair(scene, p, previous_follow_up, previous_p, scorer)
            for (_, scene), p, (_, previous_follow_up), previous_p in zip(
                sample.follow_ups,
                follow_up_plans,
                previous_scene.follow_ups,
                previous_plans,
                strict=True,
            )
        ]
        stage_two = [now for now, _ in pairs]
        previous_stage_two = []
        for _, before in pairs:
            assert before is not None  # each previous follow-up is a scene with a plan
            previous_stage_two.append(before)
    starts = np.stack([start for start, _ in sample.follow_ups])
    group = _group(current, stage_two, stage_two_weights(np.asarray(plan)[-1], starts))
    if previous is None:
        return {**group, "stage1_epdms": current["epdms"], "current_group_epdms": group["epdms"]}
    previous_starts = np.stack([start for start, _ in previous_scene.follow_ups])
    previous_weights = stage_two_weights(np.asarray(previous_plan)[-1], previous_starts)
    previous_group = _group(previous, previous_stage_two, previous_weights)
    row = {key: (group[key] + previous_group[key]) / 2 for key in group}
    row["stage1_epdms"] = (current["epdms"] + previous["epdms"]) / 2
    row["current_group_epdms"] = group["epdms"]
    row["previous_group_epdms"] = previous_group["epdms"]
    return row


def _mean(values: list[float]) -> float:
    """Mean of the evaluated (non-NaN) values; NaN when none is (EC of a planner without one)."""
    array = np.asarray(values, dtype=np.float64)
    evaluated = array[~np.isnan(array)]
    return float(evaluated.mean()) if len(evaluated) else float("nan")


@dataclass
class EPDMSReport(PlannerReport):
    """A ``PlannerReport`` whose rows hold the EPDMS columns (EC averaged where evaluated)."""

    def means(self) -> dict[str, float]:
        extra = [key for key in TWO_STAGE_KEYS if self.rows and key in self.rows[0]]
        keys = [key for key, _ in EPDMS_COLUMNS] + extra
        return {key: _mean([row[key] for row in self.rows]) for key in keys}


def _plans(planner: Planner, scenes: list[DrivingSample], inputs: list[AgentInput] | None = None):
    """(B, 8, 3) plans of ``planner`` in ``scenes`` (their own inputs unless ``inputs``)."""
    inputs = inputs if inputs is not None else [scene.agent_input() for scene in scenes]
    return planner.plan_batch(inputs, scenes if planner.requires_scene else None)


def _per_sample(flat: np.ndarray, counts: list[int]) -> list[list[np.ndarray]]:
    edges = np.cumsum([0, *counts])
    return [list(flat[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def evaluate_epdms(
    planners: list[Planner],
    samples: list[DrivingSample],
    reactive: bool = False,
    two_stage: bool = False,
    batch_size: int = 32,
) -> list[EPDMSReport]:
    """EPDMS of every planner on every sample (module docstring); ``reactive`` and ``two_stage`` need
    samples of the hard split (others have no reactive data or follow-ups).

    The previous frame is planned in the samples' ``previous_frame`` scenes when every sample of a
    batch has one (privileged planners can plan there too), else from ``previous_agent_input``
    (``Planner.plan_previous_batch``: None for privileged planners other than the expert log)."""
    if two_stage and any(not s.follow_ups for s in samples):
        raise ValueError("two-stage scoring needs samples with follow-up scenes (the hard split)")
    scorer = epdms_scorer(reactive)
    reports = []
    for planner in planners:
        report = EPDMSReport(planner.name)
        for start in range(0, len(samples), batch_size):
            chunk = samples[start : start + batch_size]
            t0 = time.perf_counter()
            plans = _plans(planner, chunk)
            previous_scenes = [s.previous_frame for s in chunk]
            has_previous_scenes = all(p is not None for p in previous_scenes)
            if has_previous_scenes:
                previous = _plans(planner, previous_scenes)
            else:
                previous = planner.plan_previous_batch(
                    [s.previous_agent_input() for s in chunk], chunk if planner.requires_scene else None
                )
            follow_ups = previous_follow_ups = None
            if two_stage:
                flat = [f for s in chunk for _, f in s.follow_ups]
                follow_ups = _per_sample(_plans(planner, flat), [len(s.follow_ups) for s in chunk])
                if has_previous_scenes and previous is not None:
                    flat = [f for p in previous_scenes for _, f in p.follow_ups]
                    counts = [len(p.follow_ups) for p in previous_scenes]
                    previous_follow_ups = _per_sample(_plans(planner, flat), counts)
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
                        previous_follow_up_plans=None
                        if previous_follow_ups is None
                        else previous_follow_ups[row],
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
    "NAVSIM_VERSION",
    "TWO_STAGE_KEYS",
    "epdms_mode",
    "epdms_scorer",
    "evaluate_baselines_epdms",
    "evaluate_epdms",
    "navsim_version",
    "score_epdms",
    "stage_two_weights",
]

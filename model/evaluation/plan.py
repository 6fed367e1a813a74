"""``worlddrive eval plan``: PDM-score a trained WorldDrive on the test split, NAVSIM-style.

For every test sample the model plans once with the 16 best anchors by the planner score S
(``WorldDrive.plan(k=16)``; rewards are computed per candidate, so the rewarder's choice among the
first K equals planning with ``k=K``) and the PDM scorer scores all 16 candidates. Every row of the
table is then a choice among them:

- ``planner`` : the top-1 by S (planner alone);
- ``rewarder top-K``: argmax of the Future-aware Rewarder over the first K (``K = config.topk`` is
  what the service runs);
- ``oracle best-of-6``: the candidate with the best true PDMS among the first 6 (privileged).

The benchmark's baselines (expert, constant velocity, ...) are scored beside it on the same samples.

``evaluate_model_epdms`` scores the model with NAVSIM v2 EPDMS instead (``model.evaluation.epdms``):
the model plans at the current frame, at the previous frame (for extended comfort) and, two-stage
on the hard split, in every follow-up scene; rows are the planner alone (k = 1) and the rewarder's
choice among the top K.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from model.data.sample import AgentInput, DrivingSample
from model.evaluation.baselines import Planner
from model.evaluation.epdms import BatchPlanner, evaluate_epdms
from model.evaluation.pdm import PDMScorer
from model.evaluation.runner import TABLE_COLUMNS, PlannerReport
from model.worlddrive import WorldDrive

CANDIDATE_POOL = 16
ORACLE_POOL = 6


@dataclass
class PlanEvaluation:
    """Per-variant PDM rows of one model on a list of samples."""

    name: str
    reports: dict[str, PlannerReport] = field(default_factory=dict)
    plan_seconds: float = 0.0
    score_seconds: float = 0.0


def agent_input_tensors(model: WorldDrive, inputs: list[AgentInput]) -> tuple[torch.Tensor, torch.Tensor]:
    """History frames at planner size (as the service prepares them) and ego-status vectors."""
    height, width = model.planner_image_size
    frames = torch.stack(
        [model.prepare_frames(list(i.camera_frames(height, width)), (height, width)) for i in inputs]
    )
    ego = torch.from_numpy(np.stack([i.ego_status.to_vector() for i in inputs]).astype(np.float32))
    return frames, ego


def model_inputs(model: WorldDrive, samples: list[DrivingSample]) -> tuple[torch.Tensor, torch.Tensor]:
    """``agent_input_tensors`` of each sample's current frame."""
    return agent_input_tensors(model, [s.agent_input() for s in samples])


def plan_function(model: WorldDrive, k: int) -> Callable[[list[AgentInput]], np.ndarray]:
    """AgentInputs -> (B, 8, 3) float64: the rewarder's choice among the planner's top ``k``."""

    def plan_inputs(inputs: list[AgentInput]) -> np.ndarray:
        frames, ego = agent_input_tensors(model, inputs)
        return model.plan(frames, ego, k=k).selected_trajectories.double().numpy()

    return plan_inputs


def evaluate_model_epdms(
    model: WorldDrive,
    samples: list[DrivingSample],
    top_ks: tuple[int, ...] = (5,),
    name: str = "worlddrive",
    reactive: bool = False,
    two_stage: bool = False,
) -> PlanEvaluation:
    """EPDMS rows of ``model`` on ``samples``: ``planner`` (k = 1) and ``rewarder top-K`` per K > 1."""
    model.eval()
    variants = {"planner": 1, **{f"rewarder top-{k}": k for k in top_ks if k > 1}}
    planners: list[Planner] = [
        BatchPlanner(f"{name}: {v}", plan_function(model, k)) for v, k in variants.items()
    ]
    reports = evaluate_epdms(planners, samples, reactive=reactive, two_stage=two_stage)
    evaluation = PlanEvaluation(name, dict(zip(variants, reports, strict=True)))
    evaluation.plan_seconds = sum(r.plan_seconds for r in reports)
    evaluation.score_seconds = sum(r.score_seconds for r in reports)
    return evaluation


def evaluate_model(
    model: WorldDrive,
    samples: list[DrivingSample],
    top_ks: tuple[int, ...] = (1, 3, 5, 10),
    name: str = "worlddrive",
    batch_size: int = 16,
    scorer: PDMScorer | None = None,
) -> PlanEvaluation:
    """Score the planner, rewarder top-K and oracle best-of-6 choices of ``model`` on ``samples``."""
    scorer = scorer or PDMScorer()
    evaluation = PlanEvaluation(name)
    variants = ["planner", *(f"rewarder top-{k}" for k in top_ks), f"oracle best-of-{ORACLE_POOL}"]
    for variant in variants:
        evaluation.reports[variant] = PlannerReport(f"{name}: {variant}")
    model.eval()
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        t0 = time.perf_counter()
        frames, ego = model_inputs(model, chunk)
        output = model.plan(frames, ego, k=CANDIDATE_POOL)
        evaluation.plan_seconds += time.perf_counter() - t0
        t0 = time.perf_counter()
        for row, sample in enumerate(chunk):
            result = scorer.score(output.trajectories[row].double().numpy(), sample.scorer_context())
            rewards = output.rewards[row].numpy()
            choices = {"planner": 0}
            for k in top_ks:
                choices[f"rewarder top-{k}"] = int(np.argmax(rewards[:k]))
            oracle = np.lexsort((result.progress[:ORACLE_POOL], result.pdms[:ORACLE_POOL]))[-1]
            choices[f"oracle best-of-{ORACLE_POOL}"] = int(oracle)
            for variant, index in choices.items():
                evaluation.reports[variant].rows.append(result.row(index))
        evaluation.score_seconds += time.perf_counter() - t0
    return evaluation


def gap_closed(pdms: float, constant_velocity: float, expert: float) -> float:
    """Share of the PDMS gap between constant velocity and the expert that ``pdms`` closes."""
    gap = expert - constant_velocity
    return float("nan") if abs(gap) < 1e-12 else (pdms - constant_velocity) / gap


def paired_difference(report: PlannerReport, reference: PlannerReport, key: str = "pdms") -> dict[str, float]:
    """Mean per-sample difference ``report - reference`` of ``key`` on the same samples, with its
    standard error (sample std / sqrt(n)) and the shares of samples where it is above / below 0."""
    if len(report.rows) != len(reference.rows) or not report.rows:
        raise ValueError(f"{report.name} and {reference.name} must score the same, non-empty samples")
    diff = np.array([a[key] - b[key] for a, b in zip(report.rows, reference.rows, strict=True)])
    se = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
    return {
        "mean": float(diff.mean()),
        "standard_error": se,
        "better": float(np.mean(diff > 1e-9)),
        "worse": float(np.mean(diff < -1e-9)),
        "samples": len(diff),
    }


def paired_vs_planner(evaluation: PlanEvaluation, key: str = "pdms") -> dict[str, dict[str, float]]:
    """``paired_difference`` of each of ``evaluation``'s rows against its own planner-alone row."""
    planner = evaluation.reports["planner"]
    return {
        variant: paired_difference(report, planner, key)
        for variant, report in evaluation.reports.items()
        if variant != "planner"
    }


def format_reports(
    reports: Sequence[PlannerReport], columns: tuple[tuple[str, str], ...] = TABLE_COLUMNS
) -> str:
    """The NAVSIM-style table (sub-scores and PDMS, or ``columns``, in %), with a name column as wide
    as needed."""
    width = max([len("Planner"), *(len(r.name) for r in reports)]) + 2
    header = f"{'Planner':<{width}}" + "".join(f"{label:>8}" for _, label in columns)
    lines = [header, "-" * len(header)]
    for report in reports:
        means = report.means()
        cells = "".join(f"{100 * means[key]:>8.1f}" for key, _ in columns)
        lines.append(f"{report.name:<{width}}{cells}")
    return "\n".join(lines)


def table_rows(reports: Sequence[PlannerReport]) -> list[dict[str, float | str]]:
    """JSON-ready rows: name plus sub-scores and PDMS (or EPDMS) as fractions."""
    return [{"planner": r.name, **r.means()} for r in reports]


__all__ = [
    "TABLE_COLUMNS",
    "PlanEvaluation",
    "agent_input_tensors",
    "evaluate_model",
    "evaluate_model_epdms",
    "format_reports",
    "gap_closed",
    "model_inputs",
    "paired_difference",
    "paired_vs_planner",
    "plan_function",
    "table_rows",
]

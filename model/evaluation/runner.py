"""Evaluate planners on benchmark samples with the PDM scorer, and format NAVSIM-style tables."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from model.data.sample import DrivingSample
from model.evaluation.baselines import Planner
from model.evaluation.pdm import PDMScorer
from model.types import validate_trajectory

TABLE_COLUMNS = (
    ("nc", "NC"),
    ("dac", "DAC"),
    ("ttc", "TTC"),
    ("comfort", "Comf."),
    ("ep", "EP"),
    ("pdms", "PDMS"),
)


@dataclass
class PlannerReport:
    """Per-sample sub-scores of one planner and the time it took (planning + scoring)."""

    name: str
    rows: list[dict[str, float]] = field(default_factory=list)
    plan_seconds: float = 0.0
    score_seconds: float = 0.0

    def means(self) -> dict[str, float]:
        return {key: float(np.mean([row[key] for row in self.rows])) for key, _ in TABLE_COLUMNS}


def evaluate(
    planners: list[Planner],
    samples: list[DrivingSample],
    scorer: PDMScorer | None = None,
    batch_size: int = 32,
) -> list[PlannerReport]:
    """Plan every sample with every planner and PDM-score the plans (each against its own sample)."""
    scorer = scorer or PDMScorer()
    reports = []
    for planner in planners:
        report = PlannerReport(planner.name)
        for start in range(0, len(samples), batch_size):
            chunk = samples[start : start + batch_size]
            inputs = [sample.agent_input() for sample in chunk]
            t0 = time.perf_counter()
            plans = planner.plan_batch(inputs, chunk if planner.requires_scene else None)
            report.plan_seconds += time.perf_counter() - t0
            t0 = time.perf_counter()
            for sample, plan in zip(chunk, plans, strict=True):
                trajectory = validate_trajectory(plan, field=f"{planner.name}.trajectory")
                report.rows.append(scorer.score(trajectory, sample.scorer_context()).row(0))
            report.score_seconds += time.perf_counter() - t0
        reports.append(report)
    return reports


def format_table(
    reports: Sequence[PlannerReport], columns: tuple[tuple[str, str], ...] = TABLE_COLUMNS
) -> str:
    """A NAVSIM-style table: sub-scores and PDMS (or ``columns``) in percent, averaged over samples."""
    header = f"{'Planner':<20}" + "".join(f"{label:>8}" for _, label in columns)
    lines = [header, "-" * len(header)]
    for report in reports:
        means = report.means()
        lines.append(f"{report.name:<20}" + "".join(f"{100 * means[key]:>8.1f}" for key, _ in columns))
    return "\n".join(lines)

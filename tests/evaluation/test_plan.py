"""``model.evaluation.plan``: the rows of ``eval plan`` and their paired differences."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.generate import iter_split
from model.evaluation.plan import evaluate_model, gap_closed, paired_difference
from model.evaluation.runner import PlannerReport


def test_plan_evaluation_rows_are_consistent(shipped):
    model = shipped
    samples = list(iter_split("test", 3))
    evaluation = evaluate_model(model, samples, top_ks=(1, 5))
    reports = evaluation.reports
    assert set(reports) == {"planner", "rewarder top-1", "rewarder top-5", "oracle best-of-6"}
    for report in reports.values():
        assert len(report.rows) == 3
    pdms = {name: np.array([row["pdms"] for row in report.rows]) for name, report in reports.items()}
    assert np.array_equal(pdms["planner"], pdms["rewarder top-1"])  # top-1 by S is the planner's plan
    assert (pdms["oracle best-of-6"] >= pdms["planner"]).all()
    assert (pdms["oracle best-of-6"] >= pdms["rewarder top-5"]).all()


def test_paired_difference_is_the_mean_per_sample_difference_with_its_standard_error():
    reference = PlannerReport("a", [{"pdms": v} for v in (0.5, 0.8, 1.0, 0.2)])
    report = PlannerReport("b", [{"pdms": v} for v in (0.7, 0.8, 0.9, 0.6)])
    paired = paired_difference(report, reference)
    # differences 0.2, 0, -0.1, 0.4: mean 0.125, sample std 0.222..., s.e. = std / 2
    assert paired["mean"] == pytest.approx(0.125)
    assert paired["standard_error"] == pytest.approx(np.std([0.2, 0, -0.1, 0.4], ddof=1) / 2)
    assert (paired["better"], paired["worse"], paired["samples"]) == (0.5, 0.25, 4)
    with pytest.raises(ValueError, match="same, non-empty samples"):
        paired_difference(report, PlannerReport("c", reference.rows[:3]))


def test_gap_closed_is_the_share_of_the_constant_velocity_to_expert_gap():
    assert gap_closed(0.9, 0.8, 1.0) == pytest.approx(0.5)
    assert np.isnan(gap_closed(0.9, 1.0, 1.0))

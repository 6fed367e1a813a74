"""EPDMS evaluation: two-stage weighting, the runner, and ``worlddrive eval baselines --metric epdms``."""

import json

import numpy as np
import pytest

from model.data.generate import make_sample
from model.evaluation.baselines import ConstantVelocityPlanner, ExpertPlanner, StandStillPlanner
from model.evaluation.epdms import (
    EPDMS_COLUMNS,
    BatchPlanner,
    epdms_scorer,
    evaluate_epdms,
    score_epdms,
    stage_two_weights,
)
from model.evaluation.runner import format_table
from worlddrive.cli import main


@pytest.fixture(scope="module")
def hard():
    return [make_sample("hard", 0), make_sample("hard", 2)]


def test_stage_two_weights_are_a_normalised_gaussian_kernel():
    # exp(-d^2 / 0.2): d = 0 -> 1, d = 0.5 -> exp(-1.25), d = 10 -> ~0
    weights = stage_two_weights(np.array([0.0, 0.0, 0.0]), np.array([[0.0, 0.0], [0.5, 0.0], [10.0, 0.0]]))
    expected = np.array([1.0, np.exp(-1.25), 0.0]) / (1.0 + np.exp(-1.25))
    np.testing.assert_allclose(weights, expected, atol=1e-12)
    far = stage_two_weights(np.array([100.0, 0.0]), np.array([[0.0, 0.0], [1.0, 0.0]]))
    np.testing.assert_allclose(far, [0.0, 1.0], atol=1e-12)  # no underflow when all are far


def test_two_stage_score_is_stage_one_times_the_weighted_follow_ups(hard):
    sample = hard[0]
    plans = [scene.expert_trajectory for _, scene in sample.follow_ups]
    row = score_epdms(sample, sample.expert_trajectory, follow_up_plans=plans, reactive=True)
    scorer = epdms_scorer(reactive=True)
    first = scorer.score(sample.expert_trajectory, sample.scorer_context()).extended.epdms[0]
    second = [
        scorer.score(p, s.scorer_context()).extended.epdms[0]
        for p, (_, s) in zip(plans, sample.follow_ups, strict=True)
    ]
    weights = stage_two_weights(sample.expert_trajectory[-1], np.stack([s for s, _ in sample.follow_ups]))
    assert row["stage1_epdms"] == pytest.approx(first)
    assert row["stage2_epdms"] == pytest.approx(float(weights @ second))
    assert row["epdms"] == pytest.approx(first * float(weights @ second))
    with pytest.raises(ValueError, match="follow-up plans"):
        score_epdms(sample, sample.expert_trajectory, follow_up_plans=plans[:2])


def test_runner_on_the_hard_split(hard):
    reports = evaluate_epdms(
        [ExpertPlanner(), ConstantVelocityPlanner(), StandStillPlanner()], hard, reactive=True, two_stage=True
    )
    expert, constant, still = (r.means() for r in reports)
    assert expert["epdms"] > 0.9 and expert["tlc"] > 0.99  # shifted follow-ups may fail
    assert constant["tlc"] < 1.0  # it drives through the red signal of hard-0000000
    assert still["ep"] == 0.0 and still["epdms"] < expert["epdms"]
    assert {"stage1_epdms", "stage2_epdms", "pdms"} <= set(expert)
    table = format_table(reports, EPDMS_COLUMNS)
    assert "EPDMS" in table and "TLC" in table and "expert" in table
    with pytest.raises(ValueError, match="follow-up"):
        evaluate_epdms([ExpertPlanner()], [make_sample("test", 0)], two_stage=True)


def test_a_plan_function_is_evaluated_like_a_planner(hard):
    # A function of AgentInputs (how a trained model plugs in): constant velocity from ego status.
    def constant_velocity(inputs):
        t = 0.5 * np.arange(1, 9)
        return np.stack([np.stack([i.ego_status.velocity[0] * t, 0 * t, 0 * t], -1) for i in inputs])

    wrapped, reference = evaluate_epdms(
        [BatchPlanner("cv_function", constant_velocity), ConstantVelocityPlanner()], hard[:1], reactive=True
    )
    assert wrapped.name == "cv_function" and wrapped.rows == reference.rows


def test_eval_baselines_cli_epdms_json(tmp_path, capsys):
    common = ["--vocabulary-samples", "16", "--num-anchors", "8", "--cache-dir", str(tmp_path), "--json"]
    assert main(["eval", "baselines", "--split", "hard", "--metric", "epdms", "--samples", "1", *common]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["split"], out["metric"], out["traffic"], out["stages"]) == ("hard", "epdms", "reactive", 2)
    metrics = out["planners"]["expert"]["metrics"]
    assert {key for key, _ in EPDMS_COLUMNS} <= set(metrics) and metrics["epdms"] > 0.9
    assert main(["eval", "baselines", "--metric", "epdms", "--samples", "2", *common]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["split"], out["traffic"], out["stages"]) == ("test", "log", 1)
    assert list(out["planners"]) == [
        "expert",
        "constant_velocity",
        "stand_still",
        "random_anchor",
        "vocabulary_oracle",
    ]
    assert main(["eval", "baselines", "--traffic", "reactive", "--samples", "1", *common]) == 2
    assert main(["eval", "baselines", "--metric", "epdms", "--stages", "2", "--samples", "1", *common]) == 2

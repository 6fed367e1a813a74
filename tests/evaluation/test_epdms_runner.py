"""EPDMS evaluation: two-stage weighting, the runner, and ``worlddrive eval baselines --metric epdms``."""

import json
from dataclasses import replace

import numpy as np
import pytest

from model.data.generate import make_sample
from model.evaluation.baselines import ConstantVelocityPlanner, ExpertPlanner, StandStillPlanner
from model.evaluation.epdms import (
    EPDMS_COLUMNS,
    NAVSIM_VERSION,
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


def test_two_stage_score_averages_the_current_and_the_previous_frame_groups(hard):
    # NAVSIM's calculate_individual_mapping_scores: per group, stage 1 x the weighted stage 2;
    # the score is the mean of the current frame's group and the previous frame's group.
    sample = hard[0]
    previous_scene = sample.previous_frame
    plans = [scene.expert_trajectory for _, scene in sample.follow_ups]
    previous_plans = [scene.expert_trajectory for _, scene in previous_scene.follow_ups]
    row = score_epdms(
        sample,
        sample.expert_trajectory,
        previous_scene.expert_trajectory,
        plans,
        reactive=True,
        previous_follow_up_plans=previous_plans,
    )
    scorer = epdms_scorer(reactive=True)

    def epdms(scene, plan, previous_plan, previous_scene_):
        context = replace(scene.scorer_context(), previous_velocity=previous_scene_.ego_status.velocity)
        return scorer.score(plan, context, previous_trajectories=previous_plan).extended.epdms[0]

    first = epdms(sample, sample.expert_trajectory, previous_scene.expert_trajectory, previous_scene)
    second = [
        epdms(s, p, q, ps)
        for p, q, (_, s), (_, ps) in zip(
            plans, previous_plans, sample.follow_ups, previous_scene.follow_ups, strict=True
        )
    ]
    weights = stage_two_weights(sample.expert_trajectory[-1], np.stack([s for s, _ in sample.follow_ups]))
    current_group = first * float(weights @ second)
    assert row["current_group_epdms"] == pytest.approx(current_group)
    assert row["epdms"] == pytest.approx((current_group + row["previous_group_epdms"]) / 2)
    assert 0.0 < row["previous_group_epdms"] <= 1.0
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
    assert out["navsim_version"] == NAVSIM_VERSION and "0a380a9" in NAVSIM_VERSION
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

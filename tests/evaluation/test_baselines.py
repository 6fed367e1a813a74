"""Baseline planners, the anchor vocabulary, the evaluation runner, pictures and the eval CLI."""

import json

import cv2
import numpy as np
import pytest

from model.data.generate import make_sample
from model.evaluation.anchors import fit_anchors
from model.evaluation.baselines import (
    ConstantVelocityPlanner,
    ExpertPlanner,
    OracleAnchorPlanner,
    Planner,
    RandomAnchorPlanner,
    StandStillPlanner,
)
from model.evaluation.pdm import PDMScorer
from model.evaluation.pictures import bev_image, camera_image, to_png
from model.evaluation.runner import evaluate, format_table
from model.types import InvalidInputError
from worlddrive.cli import main


@pytest.fixture(scope="module")
def samples():
    return [make_sample("test", i) for i in range(6)]


@pytest.fixture(scope="module")
def anchors(samples):
    rng = np.random.default_rng(0)
    t = 0.5 * np.arange(1, 9)
    fans = [
        np.stack([v * t, c * (v * t) ** 2, np.arctan(2 * c * v * t)], -1)
        for v in (0, 4, 8, 12)
        for c in (-0.02, 0, 0.02)
    ]
    return np.stack(fans) + rng.normal(0, 1e-3, (12, 8, 3))


def test_fit_anchors_recovers_clusters():
    rng = np.random.default_rng(1)
    centres = rng.normal(0, 10, (3, 8, 3))
    data = np.concatenate([c + rng.normal(0, 0.05, (50, 8, 3)) for c in centres])
    fitted = fit_anchors(data, num_anchors=3)
    assert fitted.shape == (3, 8, 3)
    distance = np.linalg.norm(fitted.reshape(3, 1, -1) - centres.reshape(1, 3, -1), axis=-1)
    assert distance.min(axis=1).max() < 0.5
    with pytest.raises(ValueError, match="at least"):
        fit_anchors(data[:2], num_anchors=3)


def test_simple_planners(samples):
    sample = samples[0]
    agent_input = sample.agent_input()
    vx, vy = sample.ego_status.velocity
    cv = ConstantVelocityPlanner().plan(agent_input)
    np.testing.assert_allclose(cv[:, 0], vx * 0.5 * np.arange(1, 9))
    assert not StandStillPlanner().plan(agent_input).any()
    np.testing.assert_array_equal(ExpertPlanner().plan(agent_input, sample), sample.expert_trajectory)


def test_anchor_planners(samples, anchors):
    sample = samples[1]
    random_planner = RandomAnchorPlanner(anchors)
    first = random_planner.plan(sample.agent_input())
    np.testing.assert_array_equal(first, random_planner.plan(sample.agent_input()))
    assert any(np.array_equal(first, a) for a in anchors)
    oracle = OracleAnchorPlanner(anchors).plan(sample.agent_input(), sample)
    scores = PDMScorer().score(anchors, sample.scorer_context()).pdms
    chosen = PDMScorer().score(oracle, sample.scorer_context()).pdms[0]
    assert chosen == pytest.approx(scores.max())


def test_runner_table_and_bad_plans(samples, anchors):
    reports = evaluate([ExpertPlanner(), StandStillPlanner()], samples[:4])
    expert, still = (r.means() for r in reports)
    assert expert["pdms"] > 0.95 and expert["pdms"] > still["pdms"]
    table = format_table(reports)
    assert "expert" in table and "PDMS" in table and "NC" in table

    class NaNPlanner(Planner):
        name = "nan"

        def plan(self, agent_input, sample=None):
            return np.full((8, 3), np.nan)

    with pytest.raises(InvalidInputError) as error:
        evaluate([NaNPlanner()], samples[:1])
    assert error.value.field == "nan.trajectory"


def test_pictures_are_png(samples, anchors):
    sample = samples[2]
    scores = PDMScorer().score(anchors, sample.scorer_context()).pdms
    bev = bev_image(sample, anchors, scores, size=256)
    cam = camera_image(sample, anchors, scores, height=64, width=128)
    assert bev.shape == (256, 256, 3) and cam.shape == (64, 128, 3)
    png = to_png(bev)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape == (256, 256, 3)
    with pytest.raises(InvalidInputError, match="scores"):
        bev_image(sample, anchors, scores[:3])
    bad = anchors.copy()
    bad[3, 2, 0] = np.nan
    with pytest.raises(InvalidInputError) as error:
        camera_image(sample, bad, scores)
    assert error.value.field == "trajectories[3]"


def test_eval_baselines_cli_json(tmp_path, capsys):
    code = main(
        [
            "eval",
            "baselines",
            "--samples",
            "3",
            "--vocabulary-samples",
            "16",
            "--num-anchors",
            "8",
            "--cache-dir",
            str(tmp_path),
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["samples"] == 3 and out["num_anchors"] == 8
    names = list(out["planners"])
    assert names == ["expert", "constant_velocity", "stand_still", "random_anchor", "vocabulary_oracle"]
    assert out["planners"]["expert"]["metrics"]["pdms"] > 0.9
    assert (tmp_path / "anchors_train16_k8.npy").exists()
    assert (
        main(["eval", "baselines", "--samples", "2", "--vocabulary-samples", "4", "--num-anchors", "8"]) == 2
    )


def test_bench_data_cli_json(capsys):
    assert (
        main(
            [
                "bench",
                "data",
                "--samples",
                "2",
                "--num-anchors",
                "16",
                "--height",
                "16",
                "--width",
                "32",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert set(out["timings"]) == {"generate", "render_13_frames", "score_one", "score_batch"}
    assert all(row["mean_ms"] > 0 for row in out["timings"].values())

"""Batch sharding, candidate choice, image metrics, the evaluations and the CLI on tiny inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.data.generate import iter_split
from model.evaluation.runner import PlannerReport
from model.training.distributed import DistributedContext
from model.training.evaluate_plan import evaluate_model, gap_closed, paired_difference
from model.training.evaluate_world_model import (
    SWAP_TIMESTEPS,
    evaluate_world_model,
    format_report,
    own_vs_expert,
    psnr,
    ssim,
)
from model.training.rewarder_phase import NUM_CANDIDATES, choose_candidates
from model.training.trainer import batch_indices
from model.worlddrive import WorldDrive


def _context(rank: int, world: int) -> DistributedContext:
    import torch

    return DistributedContext(rank, world, rank, torch.device("cpu"))


def test_replicas_draw_disjoint_rows_covering_each_epoch():
    size, batch = 12, 3  # 2 replicas x 3 rows: an epoch is 2 steps
    seen = []
    for step in range(4):
        rows = [batch_indices(size, step, batch, _context(r, 2), seed=3) for r in range(2)]
        assert not set(rows[0]) & set(rows[1])
        seen += [*rows[0], *rows[1]]
    assert sorted(seen[:12]) == list(range(12)) and sorted(seen[12:]) == list(range(12))
    assert seen[:12] != seen[12:]  # a new permutation each epoch
    again = batch_indices(size, 4, batch, _context(1, 2), seed=3)
    assert list(again) == list(batch_indices(size, 4, batch, _context(1, 2), seed=3))


def test_candidates_are_top1_three_lowest_and_three_others():
    pdms = np.array([0.9, 0.1, 0.95, 0.2, 0.8, 0.3, 0.7, 0.6, 0.99, 0.5, 0.4, 0.65, 0.85, 0.75, 0.55, 0.45])
    chosen = choose_candidates(pdms, np.random.default_rng(0))
    assert len(chosen) == NUM_CANDIDATES == len(set(chosen))
    assert chosen[0] == 0
    assert set(chosen[1:4]) == {1, 3, 5}
    assert not set(chosen[4:]) & {0, 1, 3, 5}


def test_served_candidates_are_the_served_top5_and_the_two_lowest_of_the_rest():
    pdms = np.array([0.9, 0.1, 0.95, 0.2, 0.8, 0.3, 0.7, 0.6, 0.99, 0.5, 0.4, 0.65, 0.85, 0.75, 0.55, 0.45])
    chosen = choose_candidates(pdms, np.random.default_rng(0), sampling="served")
    assert list(chosen) == [0, 1, 2, 3, 4, 5, 10]  # rows 1 and 3 are lower but already in the top-5
    assert len(chosen) == NUM_CANDIDATES
    with pytest.raises(ValueError, match="sampling"):
        choose_candidates(pdms, np.random.default_rng(0), sampling="top5")


def test_image_metrics():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    noisy = np.clip(image.astype(int) + rng.integers(-20, 21, image.shape), 0, 255).astype(np.uint8)
    assert psnr(image, image) == float("inf")
    assert ssim(image, image) == pytest.approx(1.0)
    assert 15 < psnr(noisy, image) < 30
    assert ssim(noisy, image) < ssim(image, image)
    assert gap_closed(0.9, 0.8, 1.0) == pytest.approx(0.5)


def test_plan_evaluation_rows_are_consistent(workspace):
    model = WorldDrive.from_pretrained(workspace.checkpoints["rewarder"])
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


def test_world_model_evaluation_report(workspace, tmp_path):
    model = WorldDrive.from_pretrained(workspace.checkpoints["rewarder"])
    report = evaluate_world_model(
        model, "test", 1, steps=1, trajectories=3, plot_path=tmp_path / "m.png", fid_fvd=False
    )  # FID / FVD (slow on CPU): tests/evaluation/test_generative_metrics.py
    for key in (
        "expert_vs_true_expert",
        "counterfactual_vs_true_counterfactual",
        "counterfactual_vs_true_expert",
    ):
        assert len(report[key]["psnr"]) == 9 and np.isfinite(report[key]["mean_psnr"])
        assert 0 < report[key]["mean_ssim"] <= 1
    assert report["motion_sensitivity"]["pairs"] == 3
    assert (tmp_path / "m.png").stat().st_size > 1000
    assert report["fid_fvd"] == "skipped (--no-fid-fvd)"
    swap = report["trajectory_swap"]
    assert [row["timestep"] for row in swap["timesteps"]] == list(SWAP_TIMESTEPS)
    assert swap["true_futures_mse"] > 0
    assert all(row["own_mse"] > 0 and row["ratio"] != 1.0 for row in swap["timesteps"])
    assert "trajectory swap" in format_report(report)
    paired = report["counterfactual_own_vs_expert"]
    assert paired["samples"] == 1 and np.isfinite(paired["mean_psnr_difference_db"])
    assert "own minus expert" in format_report(report)


def test_own_vs_expert_pairs_each_counterfactual_with_both_true_futures():
    rng = np.random.default_rng(0)
    own = rng.integers(0, 256, size=(3, 9, 8, 8, 3)).astype(np.uint8)
    expert = np.clip(own.astype(int) + rng.integers(-60, 61, size=own.shape), 0, 255).astype(np.uint8)
    near_own = np.clip(own.astype(int) + rng.integers(-5, 6, size=own.shape), 0, 255).astype(np.uint8)
    follows = own_vs_expert(near_own, own, expert)
    assert follows["samples"] == 3 and follows["rows_own_better"] == 1.0
    assert follows["mean_psnr_difference_db"] > 10 and follows["stderr_db"] > 0
    # Generated near the expert's future instead: the sign flips, the targets' distance does not.
    ignores = own_vs_expert(near_own, expert, own)
    assert ignores["rows_own_better"] == 0.0
    assert ignores["mean_psnr_difference_db"] == pytest.approx(-follows["mean_psnr_difference_db"])
    assert ignores["true_futures_psnr_db"] == pytest.approx(follows["true_futures_psnr_db"])
    # Per frame: a video that follows the expert for 0.5..2.5 s and its own trajectory after.
    near_expert = np.clip(expert.astype(int) + rng.integers(-5, 6, size=own.shape), 0, 255).astype(np.uint8)
    late = np.concatenate([near_expert[:, :5], near_own[:, 5:]], axis=1)
    parted = own_vs_expert(late, own, expert)
    frames = np.array(parted["per_frame_difference_db"])
    assert len(frames) == len(parted["per_frame_stderr_db"]) == 9
    assert (frames[:5] < -10).all() and (frames[5:] > 10).all()
    assert parted["per_frame_rows_own_better"] == [0.0] * 5 + [1.0] * 4
    assert frames.mean() == pytest.approx(parted["mean_psnr_difference_db"])


def test_trajectory_swap_ratio_is_one_when_the_dit_cannot_see_the_trajectory(workspace):
    model = WorldDrive.from_pretrained(workspace.checkpoints["rewarder"])
    adaln = model.world_model.transformer.time_embedding.cond_proj
    assert adaln is not None  # the cpu preset's adaLN trajectory path
    with torch.no_grad():  # tokens become the projection's bias, the adaLN path adds 0: trajectory unseen
        model.world_model.condition_proj.weight.zero_()
        adaln.weight.zero_()
    report = evaluate_world_model(model, "test", 2, steps=1, trajectories=2, plot_path=None, fid_fvd=False)
    for row in report["trajectory_swap"]["timesteps"]:
        assert row["ratio"] == pytest.approx(1.0, abs=1e-6)


def test_cli_registers_train_and_eval_commands(capsys):
    from worlddrive.cli import build_cli

    parser = build_cli().parser
    args = parser.parse_args(
        ["train", "planner", "--out", "o", "--run-dir", "r", "--representation", "scratch"]
    )
    assert args.representation == "scratch" and args.steps > 0
    args = parser.parse_args(["eval", "plan", "--samples", "5", "--json", "--compare", "a=b"])
    assert args.samples == 5 and args.compare == ["a=b"]
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "vae", "--out", "o", "--run-dir", "r", "--crop", "bad"])
    assert "HxW" in capsys.readouterr().err

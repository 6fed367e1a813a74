"""``model.evaluation.world_model``: image metrics, the report and its trajectory-swap check."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.evaluation.world_model import (
    SWAP_TIMESTEPS,
    evaluate_world_model,
    format_report,
    own_vs_expert,
    psnr,
    ssim,
)


def test_image_metrics():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    noisy = np.clip(image.astype(int) + rng.integers(-20, 21, image.shape), 0, 255).astype(np.uint8)
    assert psnr(image, image) == float("inf")
    assert ssim(image, image) == pytest.approx(1.0)
    assert 15 < psnr(noisy, image) < 30
    assert ssim(noisy, image) < ssim(image, image)


def test_world_model_evaluation_report(shipped, tmp_path):
    report = evaluate_world_model(
        shipped, "test", 1, steps=1, trajectories=3, plot_path=tmp_path / "m.png", fid_fvd=False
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


def test_trajectory_swap_ratio_is_one_when_the_dit_cannot_see_the_trajectory(shipped_copy):
    model = shipped_copy
    adaln = model.world_model.transformer.time_embedding.cond_proj
    assert adaln is not None  # the cpu preset's adaLN trajectory path
    with torch.no_grad():  # tokens become the projection's bias, the adaLN path adds 0: trajectory unseen
        model.world_model.condition_proj.weight.zero_()
        adaln.weight.zero_()
    report = evaluate_world_model(model, "test", 2, steps=1, trajectories=2, plot_path=None, fid_fvd=False)
    for row in report["trajectory_swap"]["timesteps"]:
        assert row["ratio"] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("kind", ["navsim", "nuscenes"])
def test_world_model_evaluation_on_logged_data(shipped, tmp_path, kind):
    """``--data navsim|nuscenes``: the expert against its logged future, the VAE round trip and motion
    sensitivity; the counterfactual parts say why they are procedural only."""
    from model.data.export_formats import export_nuscenes, export_openscene
    from model.data.generate import make_sample
    from model.evaluation.world_model import PROCEDURAL_ONLY

    samples = [make_sample("test", i) for i in range(2)]
    if kind == "navsim":
        export_openscene(samples, tmp_path, split="test", image_size=(72, 128))
        data, split = f"navsim:{tmp_path}", "test"
    else:
        export_nuscenes(samples, tmp_path, image_size=(90, 160))
        data, split = f"nuscenes:{tmp_path}", "all"
    report = evaluate_world_model(shipped, split, 2, steps=1, trajectories=2, fid_fvd=False, data=data)
    assert report["data"] == data and report["samples"] == 2
    for key in ("expert_vs_true_expert", "vae_round_trip_expert"):
        assert len(report[key]["psnr"]) == 9 and np.isfinite(report[key]["mean_psnr"])
    # the logged future is the rendered expert future, re-encoded as JPEG: the round trip is close
    assert report["vae_round_trip_expert"]["mean_psnr"] > 15
    for key in ("counterfactual_vs_true_counterfactual", "counterfactual_own_vs_expert", "trajectory_swap"):
        assert report[key] == PROCEDURAL_ONLY
    assert report["motion_sensitivity"]["pairs"] == 2
    text = format_report(report)
    assert data in text and PROCEDURAL_ONLY in text

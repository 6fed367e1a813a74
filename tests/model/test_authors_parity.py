"""Parity with the authors' code: their modules' outputs (tests/fixtures/authors, made by
tools/parity/make_authors_fixtures.py from TabGuigui/WorldDrive at paper-tiny widths) against ours,
after converting their checkpoint files with ``worlddrive convert authors``. fp32, atol 1e-4."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from model.checkpoint import read_config
from model.convert.authors import AuthorsFiles, ConversionError, convert_authors
from model.planner import planner_scores, select_top_k
from model.presets import WorldDriveConfig, paper_tiny_config
from model.worlddrive import WorldDrive

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "authors"
ATOL = 1e-4


def authors_files(root: Path = FIXTURES, stage1: bool = True) -> AuthorsFiles:
    return AuthorsFiles(
        tadwm_1024=root / "tadwm_1024.pkl",
        tadwm_512=root / "tadwm_512.pkl",
        stage2=root / "stage2.ckpt",
        stage1=root / "stage1.ckpt" if stage1 else None,
        anchors=root / "anchors.npy",
        cogvideox=root / "cogvideox",
    )


@pytest.fixture(scope="module")
def io() -> dict[str, torch.Tensor]:
    return torch.load(FIXTURES / "io.pt", weights_only=True)


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("authors") / "worlddrive-authors-tiny"
    convert_authors(authors_files(), out, config=paper_tiny_config(), log=lambda line: None)
    return out


@pytest.fixture(scope="module")
def model(converted: Path) -> WorldDrive:
    loaded = WorldDrive.from_pretrained(converted, preset="paper-tiny")
    loaded.set_autocast(False, False)
    return loaded


def frames(io: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    """Their normalisation of the uint8 history images (``normalize_imgs``)."""
    return (io[f"images_{key}"].float() / 255.0 - 0.5) * 2


def close(ours: torch.Tensor, theirs: torch.Tensor) -> float:
    assert ours.shape == theirs.shape, (ours.shape, theirs.shape)
    diff = (ours.float() - theirs.float()).abs().max().item()
    assert diff <= ATOL, f"max abs diff {diff:.3g} > {ATOL}"
    return diff


def test_fixtures_were_made_at_paper_tiny() -> None:
    manifest = json.loads((FIXTURES / "manifest.json").read_text())
    assert WorldDriveConfig.from_dict(manifest["config"]) == paper_tiny_config()
    assert manifest["versions"]["diffusers"] == "0.34.0"


def test_conversion_reports_what_it_did_not_load(converted: Path) -> None:
    report = json.loads((converted / "conversion.json").read_text())
    assert read_config(converted).preset == "paper-tiny"
    unused = report["unused_in_authors_forward"]
    assert any("ofs_embedding" in key for key in unused)
    assert any("refine_reward_heads.1" in key for key in unused)
    # The fixture's adapters drifted in 'training', as under Lightning: the conversion says so.
    assert any("running_mean" in line for line in report["differing_copies"])


def test_history_latents_match_their_vae_encode(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        for key in ("planner", "world"):
            close(model.vae.encode_history(frames(io, key)), io[f"history_latents_{key}"])


def test_planner_scores_and_offsets_match(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        adapted = model.adapter(io["history_latents_planner"])
        out = model.planner(adapted, io["ego_status"])
        score, _ = planner_scores(out.imitation_logits, out.sim_logits)
    close(out.visual_tokens, io["planner_visual_tokens"])
    close(score, io["planner_scores"])
    close(out.offsets, io["planner_offsets"])
    top = select_top_k(out, model.anchors, 3)
    close(top.trajectories, io["topk_trajectories"])


def test_rewarder_rewards_match(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        adapted = model.adapter(io["history_latents_planner"])
        out = model.planner(adapted, io["ego_status"])
        top = select_top_k(out, model.anchors, model.config.topk)
        rewards = model.reward_tokens(out.visual_tokens, top.anchors, top.offsets)
    close(rewards, io["rewards"])


def test_plan_end_to_end_matches(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    out = model.plan(frames(io, "planner"), io["ego_status"], k=model.config.topk)
    close(out.trajectories[:, :3], io["topk_trajectories"])
    close(out.rewards, io["rewards"])
    close(out.selected_trajectories, io["plan"])


def test_simulation_dit_step_matches(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    assert model.simulation is not None
    with torch.no_grad():
        adapted = model.simulation.adapter(io["history_latents_world"])
        close(adapted, io["dit_adapted_history"])
        future = model.simulation.world_model.generate(
            io["dit_adapted_history"], io["dit_tokens"], steps=1, initial_latents=io["dit_noise"]
        )
    close(future, io["dit_step"][:, 2:])


def test_world_model_tokens_match(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    """Their stage-2 agent's tokens for the plan (``trajencoder(traj_train=False)``: the planner's copy of
    the encoder, the summed-xy anchor distance)."""
    with torch.no_grad():
        tokens = model.planner.trajectory_encoder(
            io["plan"], model.anchors, model.config.topk, model.config.token_anchor_metric
        )
    close(tokens, io["dit_tokens"])
    with torch.no_grad():
        encoder = model.planner.trajectory_encoder
        tokens = encoder(io["token_trajectories"], model.anchors, model.config.topk, "xy_path")
        close(tokens, io["token_tokens"])
        l2_tokens = encoder(io["token_trajectories"], model.anchors, model.config.topk, "l2")
    assert (l2_tokens - io["token_tokens"]).abs().max() > 1e-3  # the metric matters here


def test_representation_dit_forward_matches(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    world_model = model.world_model
    with torch.no_grad():
        condition = world_model.condition(io["rep_adapted_history"])
        velocity = world_model(io["rep_noisy"], condition, io["rep_tokens"], io["rep_timestep"])
    close(velocity, io["rep_velocity"])


def test_without_rotary_the_dit_differs(model: WorldDrive, io: dict[str, torch.Tensor]) -> None:
    """The RoPE matters: the same weights without it miss the authors' output."""
    world_model = model.world_model
    world_model.rotary = False
    try:
        with torch.no_grad():
            condition = world_model.condition(io["rep_adapted_history"])
            velocity = world_model(io["rep_noisy"], condition, io["rep_tokens"], io["rep_timestep"])
    finally:
        world_model.rotary = True
    assert (velocity - io["rep_velocity"]).abs().max().item() > 1e-3


def test_a_tensor_the_model_lacks_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "files"
    shutil.copytree(FIXTURES, root)
    container = torch.load(root / "stage2.ckpt", weights_only=True)
    container["state_dict"]["agent.trajplanner.extra_head.weight"] = torch.zeros(3)
    torch.save(container, root / "stage2.ckpt")
    with pytest.raises(ConversionError, match="extra_head.weight"):
        convert_authors(authors_files(root, stage1=False), tmp_path / "out", config=paper_tiny_config())


def test_a_missing_or_misshaped_tensor_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "files"
    shutil.copytree(FIXTURES, root)
    container = torch.load(root / "stage2.ckpt", weights_only=True)
    del container["state_dict"]["agent.trajrefiner.visual_proj.bias"]
    torch.save(container, root / "stage2.ckpt")
    with pytest.raises(ConversionError, match="trajrefiner.visual_proj.bias"):
        convert_authors(authors_files(root, stage1=False), tmp_path / "out", config=paper_tiny_config())
    container["state_dict"]["agent.trajrefiner.visual_proj.bias"] = torch.zeros(7)
    torch.save(container, root / "stage2.ckpt")
    with pytest.raises(ConversionError, match=r"visual_proj.bias.*\[7\]"):
        convert_authors(authors_files(root, stage1=False), tmp_path / "out", config=paper_tiny_config())


def test_round_trip_through_the_authors_format(tmp_path: Path) -> None:
    """Our model written in their containers (tools/parity/authors_format.py) converts back exactly."""
    from tools.parity.authors_format import write_release

    original = WorldDrive.from_preset("paper-tiny", seed=3)
    files = write_release(original, tmp_path / "release")
    out = convert_authors(
        AuthorsFiles(**files), tmp_path / "converted", config=original.config, log=lambda _: None
    )
    converted = WorldDrive.from_pretrained(out).state_dict()
    for name, tensor in original.state_dict().items():
        assert torch.equal(converted[name], tensor), name


def test_the_command_converts_and_names_what_is_wrong(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from worlddrive.cli import main

    args = ["convert", "authors", "--tadwm-1024", str(FIXTURES / "tadwm_1024.pkl")]
    args += ["--tadwm-512", str(FIXTURES / "tadwm_512.pkl"), "--stage2", str(FIXTURES / "stage2.ckpt")]
    args += ["--anchors", str(FIXTURES / "anchors.npy"), "--cogvideox", str(FIXTURES / "cogvideox")]
    args += ["--config", str(FIXTURES / "manifest.json")]
    assert main([*args, "--out", str(tmp_path / "ok")]) == 0
    config = WorldDrive.from_pretrained(tmp_path / "ok").config
    assert dataclasses.replace(config, scheduler=paper_tiny_config().scheduler) == paper_tiny_config()
    swapped = [a.replace("tadwm_512.pkl", "stage2.ckpt") if a.endswith("tadwm_512.pkl") else a for a in args]
    assert main([*swapped, "--out", str(tmp_path / "bad")]) == 2
    assert "model_state_dict" in capsys.readouterr().out


def test_pickled_objects_need_trust_pickle(tmp_path: Path) -> None:
    import argparse

    root = tmp_path / "files"
    shutil.copytree(FIXTURES, root)
    container = torch.load(root / "stage2.ckpt", weights_only=True)
    container["hyper_parameters"] = argparse.Namespace(lr=3e-4)  # a Lightning-style pickled object
    torch.save(container, root / "stage2.ckpt")
    files = authors_files(root, stage1=False)
    with pytest.raises(ConversionError, match="--trust-pickle"):
        convert_authors(files, tmp_path / "out", config=paper_tiny_config())
    convert_authors(
        files, tmp_path / "out", config=paper_tiny_config(), trust_pickle=True, log=lambda _: None
    )

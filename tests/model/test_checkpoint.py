import datetime as dt
import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from model.checkpoint import CheckpointError, source_commit
from model.vocabulary import TrajectoryVocabulary, synthesize_kinematic_trajectories
from model.worlddrive import WorldDrive


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    model = WorldDrive.from_preset("cpu", seed=5)
    vocabulary = TrajectoryVocabulary.fit(
        synthesize_kinematic_trajectories(num=2000, seed=9), 256, source="test-fit"
    )
    model.set_vocabulary(vocabulary)
    path = tmp_path_factory.mktemp("ckpt") / "model"
    model.save_pretrained(path)
    return model, path


def _inputs(model):
    generator = torch.Generator().manual_seed(0)
    height, width = model.planner_image_size
    return torch.rand(2, 4, 3, height, width, generator=generator) * 2 - 1, torch.randn(
        2, 8, generator=generator
    )


def test_round_trip_reproduces_plan_and_vocabulary(saved):
    model, path = saved
    loaded = WorldDrive.from_pretrained(path)
    assert loaded.config == model.config and loaded.vocabulary.source == "test-fit"
    torch.testing.assert_close(loaded.anchors, model.anchors, atol=1e-5, rtol=0)
    frames, ego = _inputs(model)
    a, b = model.plan(frames, ego), loaded.plan(frames, ego)
    torch.testing.assert_close(a.rewards, b.rewards, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(a.trajectories, b.trajectories, atol=1e-4, rtol=1e-4)
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors", "vocabulary.json"]


def test_the_release_record_names_the_checkpoint_and_its_source(tmp_path):
    model = WorldDrive.from_preset("cpu", seed=5)
    model.save_pretrained(tmp_path / "worlddrive-test", version="9.9.9")
    release = WorldDrive.from_pretrained(tmp_path / "worlddrive-test").release
    assert release["name"] == "worlddrive-test" and release["version"] == "9.9.9"
    assert release["commit"] == source_commit()  # this source tree's commit (None outside git)
    assert release["saved"] == dt.date.today().isoformat()


def test_mismatched_preset_is_named(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="preset is 'cpu', expected 'paper'"):
        WorldDrive.from_pretrained(path, preset="paper")


def test_missing_tensor_is_named(saved, tmp_path):
    _, path = saved
    state = load_file(str(path / "model.safetensors"))
    del state["rewarder.reward_head.0.weight"]
    target = tmp_path / "broken"
    target.mkdir()
    save_file(state, str(target / "model.safetensors"))
    for name in ("config.json", "vocabulary.json"):
        (target / name).write_text((path / name).read_text())
    with pytest.raises(CheckpointError, match="missing tensor 'rewarder.reward_head.0.weight'"):
        WorldDrive.from_pretrained(target)


def test_wrong_shape_unknown_key_and_missing_files(saved, tmp_path):
    _, path = saved
    state = load_file(str(path / "model.safetensors"))
    state["planner.ego_status_encoder.weight"] = torch.zeros(3, 8)
    target = tmp_path / "shape"
    target.mkdir()
    save_file(state, str(target / "model.safetensors"))
    (target / "vocabulary.json").write_text((path / "vocabulary.json").read_text())
    (target / "config.json").write_text((path / "config.json").read_text())
    with pytest.raises(CheckpointError, match="'planner.ego_status_encoder.weight' has shape"):
        WorldDrive.from_pretrained(target)
    header = json.loads((path / "config.json").read_text())
    header["config"]["dit_layerz"] = 2
    (target / "config.json").write_text(json.dumps(header))
    with pytest.raises(CheckpointError, match="dit_layerz"):
        WorldDrive.from_pretrained(target)
    with pytest.raises(CheckpointError, match="config.json: missing"):
        WorldDrive.from_pretrained(tmp_path / "nowhere")


def test_checkpoint_without_later_buffers_loads_them_at_identity(saved, tmp_path):
    # A checkpoint written before the rewarder's candidate standardisation existed.
    model, path = saved
    state = load_file(str(path / "model.safetensors"))
    for name in ("rewarder.candidate_mean", "rewarder.candidate_std"):
        del state[name]
    target = tmp_path / "older"
    target.mkdir()
    save_file(state, str(target / "model.safetensors"))
    for name in ("config.json", "vocabulary.json"):
        (target / name).write_text((path / name).read_text())
    loaded = WorldDrive.from_pretrained(target)
    assert torch.equal(loaded.rewarder.candidate_mean, torch.zeros_like(loaded.rewarder.candidate_mean))
    assert torch.equal(loaded.rewarder.candidate_std, torch.ones_like(loaded.rewarder.candidate_std))


def test_fitted_candidate_standardisation_is_saved_and_used(saved, tmp_path):
    model, _ = saved
    tokens = torch.randn(50, 7, model.config.planner_dim) * 3 + 40
    model.rewarder.fit_candidate_normalization(tokens)
    flat = tokens.reshape(-1, tokens.shape[-1])
    standardized = (flat - model.rewarder.candidate_mean) / model.rewarder.candidate_std
    torch.testing.assert_close(standardized.mean(0), torch.zeros(flat.shape[1]), atol=1e-4, rtol=0)
    torch.testing.assert_close(standardized.std(0), torch.ones(flat.shape[1]), atol=1e-4, rtol=0)
    model.save_pretrained(tmp_path / "fitted")
    loaded = WorldDrive.from_pretrained(tmp_path / "fitted")
    assert torch.equal(loaded.rewarder.candidate_mean, model.rewarder.candidate_mean)
    frames, ego = _inputs(model)
    torch.testing.assert_close(loaded.plan(frames, ego).rewards, model.plan(frames, ego).rewards)
    model.rewarder.candidate_mean.zero_()  # the module fixture is shared: back to identity
    model.rewarder.candidate_std.fill_(1.0)

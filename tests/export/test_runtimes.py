"""Plan runtimes on the shipped checkpoint: parity with eager PyTorch, the export manifest's
staleness rule, and the choice with its fallbacks (a runtime missing, failing to load, failing parity)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch

from model.export import manifest, parity, runtimes
from model.export.stages import build_stages, fp32
from model.planner import PlannerOutput, select_top_k
from model.worlddrive import WorldDrive

EXPORTED = [pytest.param(name, id=name) for name in runtimes.EXPORTED]


def _installed(name: str) -> None:
    pytest.importorskip(name)


def test_stages_compute_what_the_eager_plan_path_computes(shipped, scenes):
    frames, ego = scenes
    stages = build_stages(shipped)
    with torch.no_grad(), fp32(shipped):
        adapted = stages["encoders"](frames)
        assert torch.allclose(adapted, shipped.encode_history(frames), atol=1e-5)
        out = PlannerOutput(*stages["planner"](adapted, ego))
        eager = shipped.run_planner(adapted, ego)
        for name in ("visual_tokens", "offsets", "imitation_logits", "sim_logits"):
            assert torch.equal(getattr(out, name), getattr(eager, name)), name
        top = select_top_k(out, shipped.anchors, 5)
        rewards = stages["rewarder"](out.visual_tokens, top.anchors, top.offsets)
        assert torch.equal(rewards, shipped.reward_candidates(eager, top.anchors, top.offsets))


def test_stages_follow_the_paper_topology():
    """paper-tiny: one-chunk history encode, the simulation model's candidate encoder."""
    model = WorldDrive.from_preset("paper-tiny", seed=1)
    model.set_autocast(False, False)
    frames = torch.rand(2, 4, 3, *model.planner_image_size) * 2 - 1
    stages = build_stages(model)
    with torch.no_grad():
        adapted = stages["encoders"](frames)
        assert torch.equal(adapted, model.encode_history(frames))
        out = PlannerOutput(*stages["planner"](adapted, torch.zeros(2, 8)))
        top = select_top_k(out, model.anchors, 5)
        rewards = stages["rewarder"](out.visual_tokens, top.anchors, top.offsets)
        assert torch.equal(rewards, model.reward_candidates(out, top.anchors, top.offsets))


@pytest.mark.parametrize("name", ["torchscript", *EXPORTED])
def test_runtime_matches_eager_on_test_scenes(shipped, scenes, export_root, name):
    if name in runtimes.EXPORTED:
        _installed(name)
    runtime = runtimes.build_runtime(shipped, name, batch_sizes=[1, 3], export_root=export_root)
    frames, ego = scenes
    report = parity.check_parity(shipped, runtime, frames, ego, k=5, batch_sizes=[1, 3])
    assert report.passed, report.summary()
    assert report.agreement == 1.0 and not report.disagreements
    assert report.max_trajectory_diff_m <= parity.TRAJECTORY_TOLERANCE_M
    assert report.max_reward_diff <= parity.REWARD_TOLERANCE


@pytest.mark.parametrize("name", EXPORTED)
def test_attached_runtime_serves_plan_for_any_batch_size(shipped, scenes, export_root, name):
    _installed(name)
    runtime = runtimes.build_runtime(shipped, name, export_root=export_root)
    frames, ego = scenes
    runtimes.attach(shipped, runtime)
    try:
        for batch in (1, 2, 3):  # a dynamic batch axis: no per-size graphs
            out = shipped.plan(frames[:batch], ego[:batch], k=7)
            assert out.trajectories.shape == (batch, 7, 8, 3) and set(out.timing_ms) >= {"encoders", "total"}
    finally:
        runtimes.attach(shipped, None)


def test_set_autocast_and_train_detach_the_runtime():
    model = WorldDrive.from_preset("cpu", seed=5)
    runtimes.attach(model, runtimes.PlanRuntime(model))
    model.set_autocast(False)
    assert model.plan_runtime is None
    runtimes.attach(model, runtimes.PlanRuntime(model))
    model.train()
    assert model.plan_runtime is None
    model.eval()
    with pytest.raises(ValueError, match="another model"):
        runtimes.attach(model, runtimes.PlanRuntime(WorldDrive.from_preset("cpu", seed=6)))


# ----------------------------------------------------------------------------- manifest
def _copy_export(shipped: WorldDrive, export_root: Path, tmp_path: Path, name: str = "onnxruntime") -> Path:
    """A private copy of the session's export of ``name`` (tests below break it)."""
    source = runtimes.ensure_export(shipped, name, export_root).directory
    shutil.copytree(source, tmp_path / name)
    return tmp_path / name


@pytest.mark.parametrize("name", EXPORTED)
def test_a_valid_export_is_reused(shipped, export_root, name):
    _installed(name)
    runtimes.ensure_export(shipped, name, export_root)
    again = runtimes.ensure_export(shipped, name, export_root)
    assert not again.rebuilt and again.reason == "valid"


def test_a_corrupt_or_incomplete_export_is_rebuilt(shipped, export_root, tmp_path):
    pytest.importorskip("onnxruntime")
    directory = _copy_export(shipped, export_root, tmp_path)
    key = manifest.export_key(shipped, "onnxruntime", runtimes._version("onnxruntime"))
    (directory / "planner.onnx").unlink()
    assert "missing file" in manifest.check_export(directory, key).reason
    with (directory / "encoders.onnx").open("ab") as handle:
        handle.write(b"\0")
    assert "corrupt" in manifest.check_export(directory, key).reason
    (directory / manifest.MANIFEST_FILE).unlink()  # an export interrupted before its manifest
    rebuilt = runtimes.ensure_export(shipped, "onnxruntime", tmp_path)
    assert rebuilt.rebuilt and "no manifest" in rebuilt.reason
    assert manifest.check_export(directory, key).valid


def test_other_weights_or_versions_make_an_export_stale(shipped, export_root, tmp_path):
    pytest.importorskip("onnxruntime")
    directory = _copy_export(shipped, export_root, tmp_path)
    key = manifest.export_key(shipped, "onnxruntime", runtimes._version("onnxruntime"))
    assert manifest.check_export(directory, key).valid
    other = WorldDrive.from_preset("cpu", seed=1)
    other_key = manifest.export_key(other, "onnxruntime", runtimes._version("onnxruntime"))
    stale = manifest.check_export(directory, other_key)
    assert not stale.valid and "weights_sha256" in stale.reason
    assert "runtime_version" in manifest.check_export(directory, {**key, "runtime_version": "999.0"}).reason
    assert "torch" in manifest.check_export(directory, {**key, "torch": "0.0"}).reason
    (directory / manifest.MANIFEST_FILE).write_text("{not json")
    assert "unreadable" in manifest.check_export(directory, key).reason


def test_weights_digest_changes_with_any_tensor():
    model = WorldDrive.from_preset("cpu", seed=2)
    before = manifest.weights_digest(model)
    assert manifest.weights_digest(model) == before
    with torch.no_grad():
        model.rewarder.reward_head[0].bias[0] += 1e-6
    assert manifest.weights_digest(model) != before


# ----------------------------------------------------------------------------- choosing
def test_auto_serves_a_runtime_that_passed_parity_and_says_why(shipped, export_root):
    choice = runtimes.choose_runtime(
        shipped, runtimes.RUNTIMES, export_root=export_root, parity_scenes=2, rounds=2, allow_mix=False
    )
    by_name = {c.name: c for c in choice.candidates}
    assert by_name[choice.name].status == "chosen" and by_name[choice.name].reason
    assert all(c.status in ("chosen", "ok", "missing") for c in choice.candidates), choice.summary()
    timed = [c for c in choice.candidates if c.median_ms is not None]
    assert by_name[choice.name].median_ms == min(c.median_ms for c in timed)
    assert choice.name in choice.summary() and json.dumps(choice.to_dict())


def test_a_missing_runtime_is_skipped_with_the_reason(shipped, export_root, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # what `import openvino` sees when not installed
    choice = runtimes.choose_runtime(
        shipped, ["openvino"], export_root=export_root, parity_scenes=1, rounds=1
    )
    by_name = {c.name: c for c in choice.candidates}
    assert by_name["openvino"].status == "missing" and "not installed" in by_name["openvino"].reason
    assert choice.name == "torch"


def _plant(model: WorldDrive, graphs_of: WorldDrive, root: Path) -> Path:
    """An onnxruntime export of ``graphs_of``'s weights under a manifest that claims ``model``'s: the
    stale-graphs-behind-a-lying-manifest case that only parity can catch."""
    exported = runtimes.ensure_export(graphs_of, "onnxruntime", root)
    key = manifest.export_key(model, "onnxruntime", runtimes._version("onnxruntime"))
    manifest.write_manifest(exported.directory, key)
    return exported.directory


def test_a_runtime_that_fails_parity_never_serves(shipped, tmp_path):
    pytest.importorskip("onnxruntime")
    _plant(shipped, WorldDrive.from_preset("cpu", seed=0), tmp_path)
    choice = runtimes.choose_runtime(
        shipped, ["onnxruntime"], export_root=tmp_path, parity_scenes=2, rounds=1
    )
    by_name = {c.name: c for c in choice.candidates}
    assert by_name["onnxruntime"].status == "failed_parity", choice.summary()
    assert by_name["onnxruntime"].parity["disagreements"]
    assert choice.name == "torch" and shipped.plan_runtime is None


def test_a_runtime_that_fails_to_load_falls_back(shipped, export_root, tmp_path):
    pytest.importorskip("onnxruntime")
    directory = _copy_export(shipped, export_root, tmp_path)
    (directory / "planner.onnx").write_bytes(b"not a graph")
    key = manifest.export_key(shipped, "onnxruntime", runtimes._version("onnxruntime"))
    manifest.write_manifest(directory, key)  # consistent digests: the load itself must fail
    choice = runtimes.choose_runtime(
        shipped, ["onnxruntime"], export_root=tmp_path, parity_scenes=1, rounds=1
    )
    by_name = {c.name: c for c in choice.candidates}
    assert by_name["onnxruntime"].status == "failed_load" and by_name["onnxruntime"].reason
    assert choice.name == "torch"


def test_a_per_stage_mix_computes_the_same_plans(shipped, scenes, export_root):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("openvino")
    ort = runtimes.build_runtime(shipped, "onnxruntime", export_root=export_root)
    ov = runtimes.build_runtime(shipped, "openvino", export_root=export_root)
    mixed = runtimes.MixedRuntime(shipped, {"encoders": ov, "planner": ort, "rewarder": ov})
    frames, ego = scenes
    assert parity.check_parity(shipped, mixed, frames, ego, k=5).passed
    assert mixed.describe()["stages"]["encoders"]["name"] == "openvino"


def test_a_mix_is_proposed_only_when_its_stages_save_enough(shipped):
    built = {name: runtimes.PlanRuntime(shipped) for name in ("a", "b")}
    fast_encoder = {"encoders": 5.0, "planner": 9.0, "rewarder": 9.0, "total": 23.0}
    fast_rest = {"encoders": 10.0, "planner": 5.0, "rewarder": 5.0, "total": 20.0}
    mixed = runtimes._mix(shipped, built, {"a": fast_encoder, "b": fast_rest}, best="b")
    assert (
        mixed is not None and mixed.parts["encoders"] is built["a"] and mixed.parts["planner"] is built["b"]
    )
    close = {**fast_encoder, "encoders": 9.8, "total": 27.8}  # saves 0.2 of 20 ms: below MIX_GAIN
    assert runtimes._mix(shipped, built, {"a": close, "b": fast_rest}, best="b") is None


def test_a_runtime_named_alone_serves_when_it_passes_and_torch_is_only_the_fallback(shipped):
    choice = runtimes.choose_runtime(shipped, ["torchscript"], parity_scenes=1, rounds=1)
    by_name = {c.name: c for c in choice.candidates}
    assert choice.name == "torchscript" and by_name["torchscript"].status == "chosen", choice.summary()
    assert by_name["torch"].status == "ok" and by_name["torch"].median_ms is None  # built, never timed
    assert by_name["torchscript"].reason == "the only candidate that passed"


def test_torchscript_under_bf16_passes_parity_against_eager_at_its_own_batch_sizes(shipped, scenes):
    # Under bf16 eager itself differs between batch 1 and batch 3 by more than the tolerances; the
    # graphs equal eager at each batch size, so the check compares batch with batch.
    precision = (shipped.vae_bf16, shipped.network_bf16)
    shipped.set_autocast(True)
    try:
        runtime = runtimes.TorchScriptRuntime(shipped, [1, 3])
        frames, ego = scenes
        report = parity.check_parity(shipped, runtime, frames, ego, k=5, batch_sizes=[1, 3])
        assert report.precision == "bf16" and report.passed, report.summary()
        assert report.agreement == 1.0 and not report.disagreements
    finally:
        shipped.set_autocast(*precision)

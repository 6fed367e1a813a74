import numpy as np
import pytest
import torch

from model.planner import planner_scores, select_top_k
from model.types import EgoStatus, InvalidInputError
from model.worlddrive import PlanOutput, WorldDrive


def test_plan_shapes_and_types(cpu_model, plan_inputs):
    frames, ego = plan_inputs
    out = cpu_model.plan(frames, ego, k=5)
    assert isinstance(out, PlanOutput)
    assert out.trajectories.shape == (3, 5, 8, 3) and out.trajectories.dtype == torch.float32
    assert out.planner_scores.shape == (3, 5)
    assert set(out.sub_scores) == {"imitation", "nc", "dac", "ttc", "comfort", "ep"}
    for value in out.sub_scores.values():
        assert value.shape == (3, 5) and torch.all((value >= 0) & (value <= 1))
    assert out.rewards.shape == (3, 5) and out.selected.dtype == torch.long
    assert set(out.timing_ms) == {"encoders", "planner", "rewarder", "total"}
    assert all(tensor.device.type == "cpu" for tensor in (out.trajectories, out.rewards, out.selected))


def test_top_k_order_equals_score_order_and_matches_full_ranking(cpu_model, plan_inputs):
    frames, ego = plan_inputs
    out = cpu_model.plan(frames, ego, k=16)
    assert torch.all(out.planner_scores.diff(dim=1) <= 0)
    # The score recomputed from the returned sub-scores equals the returned score.
    sub = out.sub_scores
    recomputed = (
        0.1 * sub["imitation"].log()
        + 0.5 * sub["nc"].log()
        + 0.5 * sub["dac"].log()
        + (5 * sub["ttc"] + 2 * sub["comfort"] + 5 * sub["ep"]).log()
    )
    torch.testing.assert_close(recomputed, out.planner_scores, atol=1e-4, rtol=1e-4)
    # top-5 is the prefix of top-16.
    five = cpu_model.plan(frames, ego, k=5)
    torch.testing.assert_close(five.planner_scores, out.planner_scores[:, :5])


def test_rewarder_selects_its_argmax(cpu_model, plan_inputs):
    frames, ego = plan_inputs
    out = cpu_model.plan(frames, ego, k=8)
    assert torch.equal(out.selected, out.rewards.argmax(dim=1))
    chosen = out.selected_trajectories
    assert torch.equal(chosen[1], out.trajectories[1, out.selected[1]])


def test_rows_do_not_depend_on_batch_mates(cpu_model, plan_inputs):
    frames, ego = plan_inputs
    batched = cpu_model.plan(frames, ego, k=5)
    for row in range(frames.shape[0]):
        single = cpu_model.plan(frames[row : row + 1], ego[row : row + 1], k=5)
        torch.testing.assert_close(single.rewards[0], batched.rewards[row], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(single.trajectories[0], batched.trajectories[row], atol=1e-4, rtol=1e-4)


def test_planner_score_formula():
    logits = torch.tensor([[0.0, 1.0]])
    sims = torch.zeros(1, 2, 5)  # every sigmoid 0.5
    score, sub = planner_scores(logits, sims)
    p = torch.softmax(logits, dim=-1)
    expected = 0.1 * p.log() + 0.5 * np.log(0.5) * 2 + np.log(6.0)
    torch.testing.assert_close(score, expected)
    torch.testing.assert_close(sub["imitation"], p)


def test_prepare_frames_resizes_and_normalises(cpu_model):
    images = [np.full((90, 160, 3), value, dtype=np.uint8) for value in (0, 85, 170, 255)]
    tensor = cpu_model.prepare_frames(images, cpu_model.planner_image_size)
    height, width = cpu_model.planner_image_size
    assert tensor.shape == (4, 3, height, width) and tensor.dtype == torch.float32
    torch.testing.assert_close(
        tensor[:, 0, 0, 0], torch.tensor([-1.0, -1 / 3, 1 / 3, 1.0]), atol=1e-6, rtol=0
    )
    with pytest.raises(InvalidInputError) as error:
        cpu_model.prepare_frames(images[:3], (64, 128))
    assert error.value.field == "frames"
    with pytest.raises(InvalidInputError) as error:
        cpu_model.prepare_frames([images[0].astype(np.float32)] * 4, (64, 128))
    assert error.value.field == "frames[0]"


def test_plan_rejects_bad_input_naming_the_field(cpu_model, plan_inputs):
    frames, ego = plan_inputs
    cases = [
        ((frames[:, :3], ego), {}, "frames"),
        ((frames, ego[:, :7]), {}, "ego_status"),
        ((frames, ego * float("nan")), {}, "ego_status"),
        ((frames, ego), {"k": 0}, "k"),
        ((frames, ego), {"k": 17}, "k"),
        ((frames, ego), {"k": 2.5}, "k"),
    ]
    for args, kwargs, field in cases:
        with pytest.raises(InvalidInputError) as error:
            cpu_model.plan(*args, **kwargs)
        assert error.value.field == field


def test_plan_accepts_ego_status_vectors(cpu_model, plan_inputs):
    frames, _ = plan_inputs
    status = EgoStatus(velocity=(8.0, 0.1), acceleration=(0.3, 0.0), driving_command="left")
    ego = torch.from_numpy(np.stack([status.to_vector()] * 3))
    out = cpu_model.plan(frames, ego, k=5)
    assert torch.isfinite(out.rewards).all()


def test_simulate_shapes_seeds_and_batch_equivalence(cpu_model):
    generator = torch.Generator().manual_seed(2)
    height, width = cpu_model.world_model_image_size
    frames = torch.rand(2, 4, 3, height, width, generator=generator) * 2 - 1
    trajectories = torch.from_numpy(cpu_model.vocabulary.anchors[[40, 200]].copy())
    steps_seen = []
    video = cpu_model.simulate(
        frames, trajectories, steps=2, seed=[7, 8], on_step=lambda i, n: steps_seen.append((i, n))
    )
    assert video.shape == (2, 9, height, width, 3) and video.dtype == torch.uint8
    assert steps_seen == [(1, 2), (2, 2)]
    again = cpu_model.simulate(frames, trajectories, steps=2, seed=[7, 8])
    assert torch.equal(video, again)
    single = cpu_model.simulate(frames[1:], trajectories[1:], steps=2, seed=[8])
    assert (video[1].int() - single[0].int()).abs().max() <= 1
    other_seed = cpu_model.simulate(frames[1:], trajectories[1:], steps=2, seed=[9])
    assert not torch.equal(single, other_seed)


def test_simulate_ddim_and_abort(cpu_model):
    height, width = cpu_model.world_model_image_size
    frames = torch.zeros(1, 4, 3, height, width)
    trajectory = torch.from_numpy(cpu_model.vocabulary.anchors[:1].copy())
    video = cpu_model.simulate(frames, trajectory, steps=2, seed=0, sampler="ddim")
    assert video.shape == (1, 9, height, width, 3)

    def abort(step: int, total: int) -> None:
        raise KeyboardInterrupt("cancelled")

    with pytest.raises(KeyboardInterrupt):
        cpu_model.simulate(frames, trajectory, steps=3, on_step=abort)
    with pytest.raises(InvalidInputError) as error:
        cpu_model.simulate(frames, trajectory[:, :4], steps=1)
    assert error.value.field == "trajectories"
    with pytest.raises(InvalidInputError) as error:
        cpu_model.simulate(frames, trajectory, steps=1, seed=[1, 2])
    assert error.value.field == "seed"


def test_from_preset_is_seeded():
    first = WorldDrive.from_preset("cpu", seed=3)
    second = WorldDrive.from_preset("cpu", seed=3)
    third = WorldDrive.from_preset("cpu", seed=4)
    a, b, c = (
        dict(m.named_parameters())["planner.decoder.layers.0.self_attention.q.weight"]
        for m in (first, second, third)
    )
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert first.config.preset == "cpu"
    assert first.max_plan_batch >= 1 and first.default_simulation_steps >= 1


def test_cached_constant_query_blocks_equal_the_uncached_path(cpu_model, plan_inputs):
    frames, ego = plan_inputs
    with torch.no_grad():
        adapted = cpu_model.encode_history(frames)
        cached = cpu_model.planner(adapted, ego)  # anchor queries and first self-attention block cached
        assert cpu_model.planner.decoder_queries()[1] is not None
        top = select_top_k(cached, cpu_model.anchors, 5)
        tokens = cpu_model.planner.trajectory_encoder.encode_candidates(top.anchors, top.offsets)
        cached_rewards = cpu_model.rewarder(cached.visual_tokens, tokens).rewards
    with torch.enable_grad():  # eval mode with gradients: everything recomputed
        full = cpu_model.planner(adapted, ego)
        assert cpu_model.planner.decoder_queries()[1] is None
        full_rewards = cpu_model.rewarder(full.visual_tokens, tokens).rewards
    torch.testing.assert_close(cached.imitation_logits, full.imitation_logits.detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached.offsets, full.offsets.detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached_rewards, full_rewards.detach(), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("amx", "avx512_bf16", "expected"),
    [(True, False, True), (False, True, True), (False, False, False)],
)
def test_fast_bf16_needs_native_bf16_matrix_instructions_on_cpu(monkeypatch, amx, avx512_bf16, expected):
    from model.worlddrive import fast_bf16

    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    assert fast_bf16(torch.device("cpu")) is expected
    assert fast_bf16(torch.device("meta")) is False

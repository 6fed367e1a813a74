"""The worker's VAE decode on an exported runtime: within one uint8 level of PyTorch, chosen by timing."""

from __future__ import annotations

import pytest
import torch

from model.export import decode


def test_choose_decoder_checks_times_and_keeps_simulate_within_one_level(shipped, export_root):
    pytest.importorskip("openvino")
    choice = decode.choose_decoder(shipped, ("openvino",), root=export_root, batch=1, rounds=1)
    assert choice.candidates["openvino"]["status"] in ("chosen", "ok"), choice.summary()
    assert choice.candidates["openvino"]["max_abs_diff"] <= decode.DECODE_TOLERANCE
    fastest = min(choice.candidates, key=lambda n: choice.candidates[n]["median_ms"])
    assert choice.name == fastest and (choice.decode is None) == (fastest == "torch")
    height, width = shipped.world_model_image_size
    frames = torch.rand(2, 4, 3, height, width, generator=torch.Generator().manual_seed(0)) * 2 - 1
    trajectories = torch.zeros(2, 8, 3)
    trajectories[..., 0] = torch.arange(1, 9) * 2.0
    eager = shipped.simulate(frames, trajectories, steps=1, seed=0)
    shipped.decode_runtime = decode.build_decoder(shipped, "openvino", export_root)
    try:
        exported = shipped.simulate(frames, trajectories, steps=1, seed=0)
    finally:
        shipped.decode_runtime = None
    assert (exported.int() - eager.int()).abs().max() <= 1

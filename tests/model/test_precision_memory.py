"""Precision defaults by preset and device, and the VAE's batch-1 duplication kept to small frames."""

from __future__ import annotations

import torch

from model.presets import paper_mini_config
from model.vae import DUPLICATE_MAX_PIXELS, CogVideoXVAE, build_cogvideox_vae
from model.worlddrive import default_precision, fast_bf16

CPU = torch.device("cpu")


def test_bf16_is_the_default_only_where_it_is_fast():
    fast = fast_bf16(CPU)
    assert default_precision("paper", CPU) == (fast, fast)
    assert default_precision("paper-mini", CPU) == (fast, fast)
    assert default_precision("cpu", CPU) == (False, False)  # reproducible numbers on every CPU
    for preset in ("cpu", "paper"):
        assert default_precision(preset, torch.device("cuda")) == (True, True)


def test_only_small_single_frames_are_encoded_as_two_rows():
    vae = CogVideoXVAE(build_cogvideox_vae(paper_mini_config())).eval()
    batches: list[int] = []
    vae.vae.encoder.register_forward_pre_hook(lambda _, args: batches.append(args[0].shape[0]))
    small = torch.zeros(1, 4, 3, 64, 128)
    large = torch.zeros(1, 4, 3, 256, 256)
    assert small.shape[-1] * small.shape[-2] <= DUPLICATE_MAX_PIXELS < large.shape[-1] * large.shape[-2]
    with torch.inference_mode():
        single = vae.encode_history(small)
        batches.clear()
        vae.encode_history(small)
        assert batches == [2]  # the zero chunk is cached; the 4 real frames ran as two rows
        batches.clear()
        vae.encode_history(large)
        assert batches == [1, 1]  # zero chunk (first time at this size), then the real frames, alone
        pair = vae.encode_history(small.expand(2, -1, -1, -1, -1))
    torch.testing.assert_close(single, pair[:1], rtol=0, atol=0)

import torch

from model.presets import cpu_config
from model.vae import CogVideoXVAE, build_cogvideox_vae


def _vae(autocast: bool = False) -> CogVideoXVAE:
    torch.manual_seed(0)
    return CogVideoXVAE(build_cogvideox_vae(cpu_config()), autocast_bf16=autocast).eval()


def test_cached_padding_path_equals_full_clip_encoding():
    vae = _vae()
    frames = torch.rand(2, 4, 3, 64, 128) * 2 - 1
    with torch.no_grad():
        cached = vae.encode_history(frames)
        cached_again = vae.encode_history(frames)  # now served from the padding cache
        full = vae.encode_history_reference(frames)
    assert cached.shape == (2, 2, 16, 8, 16)
    # fp32 summation order differs between oneDNN's kernels for the two clip lengths: on a 2-core AMD
    # EPYC the paths differ by up to 6e-5 (latents of std 0.35; 1e-5 held on the Xeon). A wrong padding
    # or cache is off by orders of magnitude more.
    tolerance = {"atol": 2e-4, "rtol": 1e-4}
    torch.testing.assert_close(cached, full, **tolerance)
    torch.testing.assert_close(cached_again, full, **tolerance)
    with torch.no_grad():  # a single row (encoded as two identical rows on CPU in fp32) gives the same values
        single = vae.encode_history(frames[1:])
    torch.testing.assert_close(single[0], full[1], **tolerance)
    # The zero-padding latent frame is the same for every input.
    torch.testing.assert_close(cached[0, 0], cached[1, 0])
    assert not torch.allclose(cached[0, 1], cached[1, 1])


def test_bf16_autocast_stays_close_to_fp32():
    vae = _vae()
    frames = torch.rand(1, 4, 3, 64, 128) * 2 - 1
    with torch.no_grad():
        reference = vae.encode_history(frames)
        vae.autocast_bf16 = True
        fast = vae.encode_history(frames)
    assert (fast - reference).abs().mean() < 0.05 * reference.abs().mean() + 1e-3


def test_future_clip_encodes_to_three_latents_and_decodes_to_nine_frames():
    vae = _vae()
    with torch.no_grad():
        latents = vae.encode_video(torch.rand(1, 9, 3, 64, 128) * 2 - 1)
        video = vae.decode(latents)
    assert latents.shape == (1, 3, 16, 8, 16)
    assert video.shape == (1, 9, 3, 64, 128)
    assert video.min() >= -1 and video.max() <= 1


def test_training_mode_does_not_keep_a_stale_padding_cache():
    vae = _vae()
    frames = torch.rand(1, 4, 3, 64, 128) * 2 - 1
    with torch.no_grad():
        before = vae.encode_history(frames)
        vae.train()
        for parameter in vae.vae.encoder.conv_in.parameters():
            parameter.add_(0.1)
        vae.eval()
        after = vae.encode_history(frames)
        reference = vae.encode_history_reference(frames)
    torch.testing.assert_close(after, reference, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(before, after)

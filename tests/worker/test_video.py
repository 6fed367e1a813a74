"""MP4 encoding: a real H.264 file that decodes back to the frames it was made from."""

from __future__ import annotations

import numpy as np
import pytest

from worker.video import decode_mp4, encode_mp4


def moving_square(frames: int, height: int, width: int) -> np.ndarray:
    video = np.full((frames, height, width, 3), 40, dtype=np.uint8)
    for t in range(frames):
        video[t, 8:24, 4 + 4 * t : 20 + 4 * t] = (220, 60, 30)
    return video


def test_encode_decode_round_trip() -> None:
    video = moving_square(9, 64, 96)
    data = encode_mp4(video, fps=2.0)
    assert data[4:8] == b"ftyp"
    assert data.find(b"moov") < data.find(b"mdat")  # faststart: the index comes first
    decoded, fps, codec = decode_mp4(data)
    assert codec == "h264" and fps == pytest.approx(2.0)
    assert decoded.shape == video.shape
    assert np.abs(decoded.astype(int) - video.astype(int)).mean() < 3.0


def test_odd_sizes_are_padded_to_even() -> None:
    decoded, _, _ = decode_mp4(encode_mp4(moving_square(3, 33, 47), fps=2.0))
    assert decoded.shape == (3, 34, 48, 3)


@pytest.mark.parametrize(
    ("frames", "fps"),
    [
        (np.zeros((0, 8, 8, 3), np.uint8), 2.0),
        (np.zeros((2, 8, 8), np.uint8), 2.0),
        (np.zeros((2, 8, 8, 3), np.float32), 2.0),
        (np.zeros((2, 8, 8, 3), np.uint8), 0.0),
    ],
)
def test_bad_arguments_are_refused(frames: np.ndarray, fps: float) -> None:
    with pytest.raises(ValueError):
        encode_mp4(frames, fps)

"""H.264 MP4 encoding with PyAV (it bundles FFmpeg with libx264)."""

from __future__ import annotations

import io
import tempfile
from fractions import Fraction
from pathlib import Path

import av
import numpy as np


def encode_mp4(frames: np.ndarray, fps: float, crf: int = 18) -> bytes:
    """Encode ``(T, H, W, 3)`` uint8 RGB frames as an H.264 MP4 that browsers play.

    yuv420p needs even sides, so an odd height or width is padded by repeating the last row or
    column. ``+faststart`` puts the index first, so playback starts before the download ends.
    """
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"expected (T, H, W, 3) uint8 frames, got {frames.dtype} {frames.shape}")
    if not 0 < fps <= 120:
        raise ValueError(f"fps must be in (0, 120], got {fps}")
    height, width = frames.shape[1:3]
    frames = np.pad(frames, ((0, 0), (0, height % 2), (0, width % 2), (0, 0)), mode="edge")
    rate = Fraction(fps).limit_denominator(1000)
    # faststart rewrites the file in a second pass, which needs a real file rather than a buffer.
    with tempfile.TemporaryDirectory(prefix="worlddrive-mp4-") as directory:
        path = Path(directory) / "video.mp4"
        _write(path, frames, rate, crf)
        return path.read_bytes()


def _write(path: Path, frames: np.ndarray, rate: Fraction, crf: int) -> None:
    with av.open(str(path), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(crf), "preset": "medium"}
        for image in frames:
            for packet in stream.encode(
                av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            ):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def decode_mp4(data: bytes) -> tuple[np.ndarray, float, str]:
    """Decode an MP4 into ``(T, H, W, 3)`` uint8 RGB frames, its frame rate and codec name."""
    with av.open(io.BytesIO(data), mode="r") as container:
        stream = container.streams.video[0]
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        return np.stack(frames), float(stream.average_rate or 0), stream.codec_context.name

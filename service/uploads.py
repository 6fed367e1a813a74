"""Uploaded camera frames, from bytes to pixels: base64, image decoding and resizing.

Shared by ``/plan``, ``/simulate`` and the page's helpers (:mod:`service.requests` reads the bodies).
Every failure raises :class:`service.errors.ApiError` naming the field (``frames``, ``frames[2]``,
...), a 422, never a 5xx: a wrong number of frames, an empty file, a file that is neither JPEG nor PNG
(checked by its signature, not its declared content type), an image that does not decode, one larger
than ``max_pixels`` (decompression bombs).

Decoded frames are RGB ``uint8`` arrays of shape (H, W, 3) of any size; :func:`resize_frames` brings
them to a model's resolution (bilinear, as ``WorldDrive.prepare_frames``), so a 1x1 frame is as
valid as a full-HD one.
"""

from __future__ import annotations

import base64
import binascii
import io
import warnings
from collections.abc import Sequence
from concurrent.futures import Executor

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from model.types import NUM_HISTORY_FRAMES
from service.errors import ApiError, invalid_input

JPEG_SIGNATURE = b"\xff\xd8\xff"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def decode_base64(text: object, field: str) -> bytes:
    """Decode a base64 (standard alphabet; a ``data:image/...;base64,`` prefix is allowed) string."""
    if not isinstance(text, str):
        raise invalid_input(field, "must be a base64 string")
    if text.startswith("data:"):
        _, _, text = text.partition(",")
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as error:
        raise invalid_input(field, f"not valid base64 ({error})") from error


def check_count(blobs: Sequence[object], field: str, expected: int) -> None:
    if len(blobs) != expected:
        raise invalid_input(field, f"expected {expected} frames (oldest first), got {len(blobs)}")


def decode_image(
    data: bytes,
    field: str,
    max_pixels: int,
    min_size: tuple[int, int] | None = None,
    expected_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Decode one JPEG or PNG into an RGB uint8 (H, W, 3) array, or raise a 422 naming ``field``.

    ``min_size`` (H, W): a large JPEG may be decoded at a reduced scale (JPEG draft mode) that stays at
    least this big, which is much faster when the caller resizes down anyway. ``expected_size``
    (H, W): the image must be exactly this big (checked on its header, before decoding).
    """
    if not data:
        raise invalid_input(field, "empty file")
    if not (data.startswith(JPEG_SIGNATURE) or data.startswith(PNG_SIGNATURE)):
        raise invalid_input(field, "not a JPEG or PNG image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image: Image.Image = Image.open(io.BytesIO(data), formats=("JPEG", "PNG"))
            width, height = image.size
            if width < 1 or height < 1 or width * height > max_pixels:
                raise invalid_input(field, f"{width}x{height} pixels is outside 1..{max_pixels} pixels")
            if expected_size is not None and (height, width) != expected_size:
                want = f"{expected_size[1]}x{expected_size[0]}"
                raise invalid_input(field, f"the image is {width}x{height} (width x height); expected {want}")
            if min_size is not None and image.format == "JPEG":
                image.draft("RGB", (min_size[1], min_size[0]))
            image.load()
            if image.mode != "RGB":  # grayscale, palette, RGBA, CMYK, 16-bit ...
                image = image.convert("RGB")
    except ApiError:
        raise
    except (
        UnidentifiedImageError,
        OSError,
        SyntaxError,
        ValueError,
        Image.DecompressionBombError,
        Image.DecompressionBombWarning,
    ) as error:
        raise invalid_input(field, f"image could not be decoded ({error})") from error
    return np.asarray(image)


def decode_frames(
    blobs: Sequence[bytes],
    field: str,
    max_pixels: int,
    min_size: tuple[int, int] | None = None,
    helper: Executor | None = None,
    expected: int = NUM_HISTORY_FRAMES,
) -> list[np.ndarray]:
    """Check the count, then decode every frame (``field[i]`` names the first bad one).

    With a ``helper`` executor the first half of the frames decode there while the caller decodes
    the rest: Pillow releases the GIL while it decodes, so with an idle core one request's frames
    decode in less wall time.
    """
    check_count(blobs, field, expected)

    def decode(index: int) -> np.ndarray:
        return decode_image(blobs[index], f"{field}[{index}]", max_pixels, min_size)

    if helper is None or len(blobs) < 2:
        return [decode(index) for index in range(len(blobs))]
    half = len(blobs) // 2
    try:
        offloaded = [helper.submit(decode, index) for index in range(half)]
    except RuntimeError:  # the helper was shut down (the service is stopping): decode here
        return [decode(index) for index in range(len(blobs))]
    try:
        own = [decode(index) for index in range(half, len(blobs))]
    except ApiError:
        for future in offloaded:  # a lower index that failed too is the one reported
            future.result()
        raise
    return [future.result() for future in offloaded] + own


def resize_frames(images: Sequence[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """Decoded frames at ``size`` (H, W), stacked: (N, H, W, 3) uint8, bilinear (OpenCV)."""
    height, width = size
    return np.stack([cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR) for image in images])

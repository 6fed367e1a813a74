"""Camera-frame uploads: reading multipart ``frames`` files or base64 JSON strings, and decoding them.

Shared by ``/plan`` and ``/simulate``. Every failure raises :class:`service.errors.ApiError` naming the
field (``frames``, ``frames[2]``, ...), so bad uploads become 4xx answers, never 5xx:

* a wrong number of frames, an empty file, a file that is neither JPEG nor PNG (checked by its
  signature, not its declared content type), an image that does not decode, one larger than
  ``max_pixels`` (decompression bombs) -> 422;
* a body that is not valid multipart -> 400; a wrong ``Content-Type`` -> 415.

Decoded frames are RGB ``uint8`` arrays of shape (H, W, 3); any size is accepted (the model resizes).
"""

from __future__ import annotations

import base64
import binascii
import io
import warnings
from collections.abc import Sequence
from concurrent.futures import Executor

import numpy as np
from PIL import Image, UnidentifiedImageError
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request

from model.types import NUM_HISTORY_FRAMES
from service.errors import ApiError, invalid_input

JPEG_SIGNATURE = b"\xff\xd8\xff"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MULTIPART = "multipart/form-data"
JSON = "application/json"

# The OpenAPI schema of the multipart ``frames`` part, shared by /plan and /simulate.
FRAMES_PART_SCHEMA: dict[str, object] = {
    "type": "array",
    "items": {"type": "string", "format": "binary"},
    "minItems": NUM_HISTORY_FRAMES,
    "maxItems": NUM_HISTORY_FRAMES,
    "description": "four JPEG or PNG files, oldest first (t = -1.5, -1.0, -0.5, 0 s); "
    "any size, resized to the model's resolution",
}


def media_type(request: Request) -> str:
    """The request's media type, lower case, without parameters ('' when absent)."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def require_media_type(request: Request, allowed: Sequence[str]) -> str:
    """The request's media type if it is one of ``allowed``, else a 415 naming the header."""
    kind = media_type(request)
    if kind not in allowed:
        shown = kind or "none"
        raise ApiError(
            415, "unsupported_media_type", f"got {shown}; send one of {list(allowed)}", "Content-Type"
        )
    return kind


async def read_form(request: Request, max_files: int, max_fields: int = 16) -> FormData:
    """Parse a multipart body (the caller has checked the media type); malformed bodies give 400."""
    try:
        return await request.form(max_files=max_files, max_fields=max_fields)
    except StarletteHTTPException as error:
        raise ApiError(400, "malformed_multipart", str(error.detail), "body") from error


async def form_files(form: FormData, field: str) -> list[bytes]:
    """The bytes of every file sent as ``field``; a text value there is a 422."""
    blobs = []
    for index, value in enumerate(form.getlist(field)):
        if not isinstance(value, UploadFile):
            raise invalid_input(f"{field}[{index}]", "must be a file part (filename=...), not a text field")
        blobs.append(await value.read())
    return blobs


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
    data: bytes, field: str, max_pixels: int, min_size: tuple[int, int] | None = None
) -> np.ndarray:
    """Decode one JPEG or PNG into an RGB uint8 (H, W, 3) array, or raise a 422 naming ``field``.

    ``min_size`` (H, W): a large JPEG may be decoded at a reduced scale (JPEG draft mode) that stays at
    least this big, which is much faster when the caller resizes down anyway.
    """
    if not data:
        raise invalid_input(field, "empty file")
    if not (data.startswith(JPEG_SIGNATURE) or data.startswith(PNG_SIGNATURE)):
        raise invalid_input(field, "not a JPEG or PNG image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data), formats=("JPEG", "PNG"))
            width, height = image.size
            if width < 1 or height < 1 or width * height > max_pixels:
                raise invalid_input(field, f"{width}x{height} pixels is outside 1..{max_pixels} pixels")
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
    expected: int,
    max_pixels: int,
    min_size: tuple[int, int] | None = None,
    helper: Executor | None = None,
) -> list[np.ndarray]:
    """Check the count, then decode every frame (``field[i]`` names the first bad one).

    With a ``helper`` executor the first half of the frames decode there while the caller decodes
    the rest (Pillow releases the GIL while it decodes): on an otherwise idle core one request's
    decode takes less time (about a fifth less in the 2-core machine's server, service/README.md).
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

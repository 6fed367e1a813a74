"""Reading the bodies of ``/plan`` and ``/simulate``: four camera frames plus fields, as multipart or JSON.

Both endpoints take the same two variants (see :mod:`service.schemas.frames`) and parse them here:

* :func:`require_body` checks the headers (``Content-Type``, an empty ``Content-Length``) before
  anything reads the body, so a malformed request is a 4xx ahead of any admission decision;
* :func:`read_frames_upload` returns the frames' encoded bytes (decoded later, in a worker thread, by
  :mod:`service.uploads`) and the fields, validated by one pydantic model per resource in both
  variants: a multipart text part holds its field's JSON value (``5``, ``{"velocity": ...}``), so
  ``k=5`` as a form field and ``"k": 5`` in JSON are the same value checked by the same rule.

Every failure is an :class:`service.errors.ApiError` naming the field (``k``, ``ego_status.velocity``,
``frames[2]``, ``Content-Type``, ``body``): 415 for a wrong media type, 400 for a body that is not
valid multipart, 422 otherwise.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from pydantic import BaseModel, ValidationError
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect, Request

from model.types import NUM_HISTORY_FRAMES
from service.errors import ApiError, client_closed, invalid_input
from service.schemas.frames import FRAMES_FIELD
from service.uploads import decode_base64

MULTIPART = "multipart/form-data"
JSON = "application/json"
BODY_MEDIA_TYPES = (MULTIPART, JSON)
# Parts a multipart body may have: a few more files than frames (so five frames are "expected four",
# a 422 naming the field, not a parser limit) and more fields than any resource declares.
MAX_FORM_FILES = NUM_HISTORY_FRAMES + 4
MAX_FORM_FIELDS = 16

FieldsT = TypeVar("FieldsT", bound=BaseModel)


@dataclass(frozen=True)
class FramesUpload(Generic[FieldsT]):
    """A parsed body: the frames' encoded bytes, oldest first, and the validated fields."""

    frames: list[bytes]
    fields: FieldsT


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


def require_body(request: Request, allowed: Sequence[str] = BODY_MEDIA_TYPES) -> str:
    """Check what the headers say about the body, before it is read: its media type (415) and that it
    is not declared empty (422). Returns the media type."""
    kind = require_media_type(request, allowed)
    if request.headers.get("content-length", "").strip() == "0":
        raise invalid_input("body", "the body is empty")
    return kind


def validation_error(error: ValidationError, prefix: str = "") -> ApiError:
    """A pydantic error as a 422 naming its first field (``ego_status.velocity.0``, ``k``)."""
    first = error.errors()[0]
    location = ".".join(str(part) for part in first.get("loc", ()))
    field = f"{prefix}.{location}" if prefix and location else (prefix or location or "body")
    return invalid_input(field, first.get("msg", "invalid value"))


def validate_json(model: type[FieldsT], data: bytes | str, prefix: str = "") -> FieldsT:
    """``model`` (strict: no strings for numbers, no numbers for booleans) from JSON, or a 422."""
    try:
        return model.model_validate_json(data, strict=True)
    except ValidationError as error:
        raise validation_error(error, prefix) from error


async def read_form(request: Request) -> FormData:
    """Parse a multipart body (the caller has checked the media type); malformed bodies give 400, a
    client that leaves while it is read 499."""
    try:
        return await request.form(max_files=MAX_FORM_FILES, max_fields=MAX_FORM_FIELDS)
    except StarletteHTTPException as error:
        raise ApiError(400, "malformed_multipart", str(error.detail), "body") from error
    except ClientDisconnect as error:
        raise client_closed() from error


async def read_body(request: Request) -> bytes:
    """The whole body; a client that leaves while it is read is a 499."""
    try:
        return await request.body()
    except ClientDisconnect as error:
        raise client_closed() from error


async def form_files(form: FormData, field: str) -> list[bytes]:
    """The bytes of every file sent as ``field``; a text value there is a 422."""
    blobs = []
    for index, value in enumerate(form.getlist(field)):
        if not isinstance(value, UploadFile):
            raise invalid_input(f"{field}[{index}]", "must be a file part (filename=...), not a text field")
        blobs.append(await value.read())
    return blobs


def form_value(form: FormData, name: str) -> object:
    """The JSON value of text part ``name`` (sent once); a text that is not JSON stays a string, so
    the field's own rule names what it expected ("a valid integer")."""
    values = form.getlist(name)
    if len(values) > 1 or not isinstance(values[0], str):
        raise invalid_input(name, "send it once, as a text field holding its JSON value")
    text = values[0].strip()
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        if text.startswith(("{", "[")):  # meant as an object or array
            raise invalid_input(name, f"not valid JSON ({error.msg})") from error
        return text


async def read_frames_upload(
    request: Request, kind: str, fields: type[FieldsT], json_body: type[FieldsT]
) -> FramesUpload[FieldsT]:
    """Read and validate a body of either variant (``kind``, from :func:`require_body`).

    ``fields``: the model of everything but the frames; ``json_body``: the JSON variant, ``fields``
    plus ``frames`` as base64 strings.
    """
    if kind == MULTIPART:
        form = await read_form(request)
        expected = {FRAMES_FIELD, *fields.model_fields}
        unknown = sorted(set(form.keys()) - expected)
        if unknown:
            raise invalid_input(unknown[0], f"unknown form field; expected {sorted(expected)}")
        values = {name: form_value(form, name) for name in fields.model_fields if name in form}
        parsed = validate_json(fields, json.dumps(values))  # the same strict rules as a JSON body
        if FRAMES_FIELD not in form:
            raise invalid_input(FRAMES_FIELD, f"missing: send {NUM_HISTORY_FRAMES} files named 'frames'")
        return FramesUpload(await form_files(form, FRAMES_FIELD), parsed)
    body = validate_json(json_body, await read_body(request))
    frames = getattr(body, FRAMES_FIELD)
    return FramesUpload([decode_base64(text, f"{FRAMES_FIELD}[{i}]") for i, text in enumerate(frames)], body)

"""Schemathesis hooks of the live fuzz run (tests/service/test_openapi_fuzz.py), loaded by the
schemathesis command through ``SCHEMATHESIS_HOOKS``.

They tell the fuzzer what a JSON schema cannot state:

* a ``format: byte`` string of this API is a base64 JPEG or PNG and a ``format: binary`` one (a
  multipart ``frames`` file) is a JPEG or PNG file: every one is a camera frame, so schema-valid
  requests carry frames the service can decode;
* which 503s are the documented ones (:func:`only_documented_503s`);
* which 422s answer a schema-valid request on purpose (:data:`RULES_A_SCHEMA_CANNOT_STATE`): rules
  between fields, or on the state of earlier requests. :func:`keep_failure` drops exactly those
  "schema-valid request rejected" findings, by the field and reason the answer names; any other 422
  on valid data still fails the run.
"""

from __future__ import annotations

import base64
import io

import numpy as np
import schemathesis
from hypothesis import strategies as st
from PIL import Image
from schemathesis.openapi.checks import RejectedPositiveData
from schemathesis.transport.serialization import Binary

# (method, path) -> {field: a phrase of the reason}: the 422s that schema-valid requests may get.
RULES_A_SCHEMA_CANNOT_STATE: dict[tuple[str, str], dict[str, str]] = {
    ("POST", "/simulate"): {
        "trajectory": "m from the ego",  # a pose's distance: two numbers together
        "Idempotency-Key": "was already used",  # the key names an earlier job with another body
        "webhook": "webhooks are off",  # a setting: no host is allowed (WORLDDRIVE_WEBHOOK_HOSTS)
    },
    ("POST", "/streams"): {
        "id": "header differ",  # the body's id and the X-Stream-Id header: two fields together
        "width": "pixels a frame may have",  # width x height over WORLDDRIVE_MAX_IMAGE_PIXELS
    },
    ("POST", "/streams/{stream_id}/plan"): {
        "timestamp": "is not after",  # the stream's previous tick: state
        "frame": "(width x height); expected",  # the size the stream was opened for: state
    },
    ("POST", "/web/render/camera.png"): {
        "rewards": "rewards for",  # one reward per candidate
        "selected": "below the number of candidates",
        "frame": "when no scene is given",  # a frame is required without a scene
        "candidates": "m from the ego",
    },
    ("POST", "/web/render/bev.png"): {
        "rewards": "rewards for",
        "selected": "below the number of candidates",
        "candidates": "m from the ego",
    },
}

# Answers the service gives on purpose when it cannot serve a request in time; each has Retry-After.
DOCUMENTED_503_CODES = frozenset(
    {"queue_full", "deadline_unmeetable", "deadline_expired", "not_accepting", "queue_unavailable"}
)


def _image(draw_format: str, height: int, width: int, seed: int) -> bytes:
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, draw_format)
    return buffer.getvalue()


@st.composite
def image_files(draw: st.DrawFn, kind: str) -> bytes:
    """A ``kind`` (JPEG or PNG) file of random pixels, 1..48 x 1..48 of them."""
    return _image(kind, draw(st.integers(1, 48)), draw(st.integers(1, 48)), draw(st.integers(0, 2**16)))


@st.composite
def base64_frames(draw: st.DrawFn) -> str:
    """A base64 JPEG or PNG, sometimes as a data URL."""
    kind = draw(st.sampled_from(["JPEG", "PNG"]))
    prefix = draw(st.sampled_from(["", f"data:image/{kind.lower()};base64,"]))
    return prefix + base64.b64encode(draw(image_files(kind))).decode()


schemathesis.openapi.format("byte", base64_frames())
schemathesis.openapi.format("binary", st.sampled_from(["JPEG", "PNG"]).flatmap(image_files).map(Binary))


@schemathesis.check
def only_documented_503s(ctx, response, case) -> None:
    """A 5xx only as a documented refusal: 503 in the error format, a known code, Retry-After."""
    if response.status_code < 500:
        return
    assert response.status_code == 503, f"{response.status_code} is a server error"
    assert response.headers.get("retry-after"), "a 503 without Retry-After"
    code = response.json()["error"]["code"]
    assert code in DOCUMENTED_503_CODES, f"503 with an undocumented code {code!r}"


@schemathesis.hook
def filter_failure(context, failure, case, response) -> bool:
    """Keep every finding except a 422 on valid data that names one of the rules above."""
    return keep_failure(failure, case.method.upper(), case.operation.path, response)


def keep_failure(failure: object, method: str, path: str, response) -> bool:
    if not isinstance(failure, RejectedPositiveData) or response.status_code != 422:
        return True
    rules = RULES_A_SCHEMA_CANNOT_STATE.get((method, path), {})
    error = response.json()["error"]
    field = (error.get("field") or "").split("[")[0]
    return not (field in rules and rules[field] in error.get("reason", ""))

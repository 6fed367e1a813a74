"""The camera-frame part of the ``/plan`` and ``/simulate`` request bodies.

Both take four frames (JPEG or PNG, oldest first: t = -1.5, -1.0, -0.5, 0 s) of any size, resized to
the model's resolution. As multipart/form-data they are four ``frames`` file parts beside the other
fields, each a text part holding the field's JSON value (``3``, ``{"velocity": ...}``); as JSON they
are base64 strings. The schemas below state what ``service.uploads`` checks: a base64 string of the
standard alphabet, padded, not empty (a ``data:`` URL prefix is allowed).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, Field

from model.types import NUM_HISTORY_FRAMES

FRAMES_FIELD = "frames"
FRAMES_DESCRIPTION = (
    "four JPEG or PNG frames of the front camera, oldest first (t = -1.5, -1.0, -0.5, 0 s); any size, "
    "resized to the model's resolution"
)
# Non-empty standard base64 with its padding, after an optional data URL prefix (service.uploads).
BASE64_PATTERN = r"^(data:[^,]*,)?([A-Za-z0-9+/]{4})*([A-Za-z0-9+/]{4}|[A-Za-z0-9+/]{3}=|[A-Za-z0-9+/]{2}==)$"

# Checked by service.uploads.decode_base64 (errors name ``frames[i]``); the schema states the rule.
Base64Frame = Annotated[
    str,
    Field(
        json_schema_extra={
            "format": "byte",
            "minLength": 4,
            "pattern": BASE64_PATTERN,
            "description": "a JPEG or PNG file, base64 (a data:image/...;base64, prefix is allowed)",
        }
    ),
]
Base64Frames = Annotated[
    list[Base64Frame],
    Field(min_length=NUM_HISTORY_FRAMES, max_length=NUM_HISTORY_FRAMES, description=FRAMES_DESCRIPTION),
]

# The multipart ``frames`` parts.
FRAMES_PART_SCHEMA: dict[str, object] = {
    "type": "array",
    "items": {"type": "string", "format": "binary"},
    "minItems": NUM_HISTORY_FRAMES,
    "maxItems": NUM_HISTORY_FRAMES,
    "description": FRAMES_DESCRIPTION,
}
FRAMES_PART_ENCODING = {"contentType": "image/jpeg, image/png"}


def form_schema(fields: type[BaseModel], ref_template: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The multipart/form-data schema of a body with ``frames`` files plus ``fields``' fields, its
    ``encoding`` (object and array fields travel as JSON parts) and the models it references.

    A form part cannot be null, so a field that may be null in JSON is documented as its non-null
    variant here (leave it out instead)."""
    schema = fields.model_json_schema(ref_template=ref_template)
    properties: dict[str, Any] = {FRAMES_FIELD: FRAMES_PART_SCHEMA}
    encoding: dict[str, Any] = {FRAMES_FIELD: FRAMES_PART_ENCODING}
    for name, prop in schema["properties"].items():
        variants = [variant for variant in prop.get("anyOf", [prop]) if variant.get("type") != "null"]
        part = {key: value for key, value in prop.items() if key not in ("anyOf", "default", "title")}
        if "anyOf" in prop:
            part.update(variants[0])
        properties[name] = part
        if part.get("type") in ("object", "array") or "$ref" in part:
            encoding[name] = {"contentType": "application/json"}
    body = {
        "type": "object",
        "required": [FRAMES_FIELD, *schema.get("required", [])],
        "properties": properties,
        "additionalProperties": False,
    }
    return {"schema": body, "encoding": encoding}, schema.get("$defs", {})

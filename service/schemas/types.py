"""Field types shared by the request models."""

from __future__ import annotations

from pydantic import BeforeValidator


def _integral(value: object) -> object:
    # JSON Schema's "integer" includes 2.0; pydantic's strict int does not (booleans stay refused).
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


# An integer as JSON Schema means it: 2 or 2.0, never "2" or true (the request models are strict).
# Last in the metadata, after any Field bounds (placed first, the bounds leave the JSON schema).
INTEGRAL = BeforeValidator(_integral)

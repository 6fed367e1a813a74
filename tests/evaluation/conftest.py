"""Shared by the evaluation tests: the shipped checkpoint, loaded once."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.worlddrive import WorldDrive

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "worlddrive-cpu"


@pytest.fixture(scope="session")
def shipped() -> WorldDrive:
    """The shipped cpu checkpoint (read-only: a test that changes weights loads its own copy)."""
    return WorldDrive.from_pretrained(SHIPPED)


@pytest.fixture()
def shipped_copy() -> WorldDrive:
    """A fresh copy of the shipped checkpoint, for a test that changes its weights."""
    return WorldDrive.from_pretrained(SHIPPED)

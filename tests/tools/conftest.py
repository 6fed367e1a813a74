"""Fixtures of the tools' tests: one real CPU-preset model, shared by the session."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def model():
    from model.worlddrive import WorldDrive

    return WorldDrive.from_preset("cpu", seed=0)

"""Fixtures of the service tests: one real CPU-preset model and a started app around it."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

sys.path.insert(0, str(Path(__file__).parent))  # service_testkit, imported by the test modules

from service_testkit import make_client  # noqa: E402


@pytest.fixture(scope="session")
def model():
    from model.worlddrive import WorldDrive

    return WorldDrive.from_preset("cpu", seed=0)


@pytest.fixture(scope="module")
def client(model) -> Iterator[TestClient]:
    """A started app (lifespan run: warmed up and ready) around the shared model."""
    with make_client(model) as test_client:
        yield test_client

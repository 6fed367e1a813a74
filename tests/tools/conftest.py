"""Fixtures of the tools' tests: one real CPU-preset model, shared by the session.

The tools' tests import two helpers of other test folders: ``tests/live_server.py`` (a real uvicorn
server, shared with the browser tests) and ``tests/service/service_testkit.py`` (a started app
around a model). Both folders go on ``sys.path`` here, so ``pytest tests/tools`` runs on its own.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).parents[1]
for folder in (TESTS, TESTS / "service"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))


@pytest.fixture(scope="session")
def model():
    from model.worlddrive import WorldDrive

    return WorldDrive.from_preset("cpu", seed=0)

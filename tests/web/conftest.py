"""Fixtures of the web tests: one live server (real app, real model, embedded worker) for the browser
and README tests; tests/live_server.py is shared with the load-test tests."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1]))

from live_server import live_server  # noqa: E402


@pytest.fixture(scope="session")
def base_url(tmp_path_factory):
    """A started WorldDrive server on a free port: random-init cpu model, SQLite jobs, its own worker."""
    from service.app import create_app
    from worlddrive.settings import Settings

    settings = Settings(
        _env_file=None,
        checkpoint=None,
        latency_budget_ms=60_000.0,  # functional tests: a loaded CI machine must not see load shedding
        max_batch_size=2,
        warmup=False,
        data_dir=tmp_path_factory.mktemp("web-data"),
        simulation_worker="process",
        simulation_max_steps=20,
        # The runtime choices (auto, the default) take seconds; test_plan_runtime.py covers them.
        plan_runtime="torch",
        simulation_decode_runtime="torch",
    )
    with live_server(create_app(settings)) as base:
        yield base

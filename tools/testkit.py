"""Helpers shared by the tests and the tools: the Redis test server's URL, key prefixes no other run
uses, and sample simulation inputs (the tests of the queue, the worker and the simulate API;
``worlddrive bench simulate`` and ``simulate-faults``)."""

from __future__ import annotations

import os
import secrets

import numpy as np

from worker.jobs import SimulationInput

DEFAULT_TEST_REDIS_URL = "redis://127.0.0.1:6379/15"


def redis_test_url() -> str:
    """WORLDDRIVE_TEST_REDIS_URL if a server answers there. Otherwise the calling test is skipped with
    a reason, or fails when WORLDDRIVE_REQUIRE_REDIS=1 (as CI sets)."""
    import pytest
    import redis

    url = os.environ.get("WORLDDRIVE_TEST_REDIS_URL", DEFAULT_TEST_REDIS_URL)
    try:
        redis.Redis.from_url(url, socket_connect_timeout=1.0).ping()
    except redis.exceptions.RedisError as error:
        reason = f"no Redis server at {url} ({error}); set WORLDDRIVE_TEST_REDIS_URL or start redis-server"
        if os.environ.get("WORLDDRIVE_REQUIRE_REDIS") == "1":
            pytest.fail(reason + " [WORLDDRIVE_REQUIRE_REDIS=1]")
        pytest.skip(reason)
    return url


def unique_prefix(hash_tag: bool = False) -> str:
    """A key prefix no other test run uses, so tests share the Redis database safely; with
    ``hash_tag``, as a hash tag (``{worlddrive-test:<hex>}:``: the queue in one cluster slot)."""
    name = f"worlddrive-test:{secrets.token_hex(6)}"
    return f"{{{name}}}:" if hash_tag else f"{name}:"


def delete_prefix(url: str, prefix: str) -> None:
    """Delete every key under ``prefix`` (also on a ``redis+cluster://`` one-node test cluster)."""
    import redis

    from worker.queue.redis_keys import glob_escape

    client = redis.Redis.from_url(url.replace("+cluster", "", 1))
    for key in list(client.scan_iter(match=glob_escape(prefix) + "*", count=1000)):
        client.delete(key)  # one at a time: a cluster refuses a DEL across slots
    client.close()


def sample_input(height: int, width: int, seed: int = 0) -> SimulationInput:
    """Random history frames and a gentle straight-ahead trajectory."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(4, height, width, 3), dtype=np.uint8)
    trajectory = np.stack([np.linspace(1.0, 16.0, 8), np.zeros(8), np.zeros(8)], axis=1).astype(np.float32)
    return SimulationInput(frames=frames, trajectory=trajectory)

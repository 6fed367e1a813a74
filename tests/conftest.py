"""Suite-wide test configuration: which modules are the slow, end-to-end part of the suite.

`make test` runs everything; `make test-fast` (`pytest -m "not slow"`) runs the rest, the unit
subset, which starts no live server, browser, worker process or training run.
"""

from __future__ import annotations

from pathlib import Path

import pytest

TESTS = Path(__file__).parent

# Module -> why it is slow. Tests may also carry @pytest.mark.slow themselves.
SLOW_MODULES = {
    "web/test_browser.py": "headless Chromium against a live server",
    "web/test_readme.py": "the README's examples against a live server",
    "service/test_openapi_fuzz.py": "schemathesis against live servers",
    "service/test_stream_routing.py": "nginx in front of two live servers",
    "service/test_simulate_worker.py": "embedded worker processes on SQLite and Redis",
    "service/test_device_cli.py": "serve and worker processes started with a device they lack",
    "tools/test_bench_plan.py": "bench plan against a live server",
    "tools/loadtest/test_drive.py": "a fleet of vehicle processes against a live server",
    "training/test_curriculum.py": "every training phase for a few steps",
    "training/test_distributed.py": "torchrun with two gloo processes",
    "training/test_paper_mini.py": "the paper-mini curriculum for a few steps",
    "training/test_sharded.py": "torchrun with two gloo processes sharding the DiT (FSDP2)",
    "worker/test_model_worker.py": "worker processes running the model",
    "test_reproduce_script.py": "the whole training sequence at smoke scale",
    "evaluation/test_closed_loop_cli.py": "closed-loop episodes in worker processes and through the CLI",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    slow = {(TESTS / name).resolve() for name in SLOW_MODULES}
    for item in items:
        if Path(str(item.fspath)).resolve() in slow:
            item.add_marker(pytest.mark.slow)

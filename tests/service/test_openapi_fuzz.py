"""Schemathesis against a live server (real HTTP), every check, every phase, at a small example count.

The run is the command line's (``schemathesis run ... --checks all``): examples, coverage (boundary
values, missing and undeclared methods, empty and malformed values), fuzzing (positive and negative)
and stateful (links between operations). Besides no 5xx, that checks status codes, content types,
response headers and bodies against the schema, that schema-valid requests are accepted and
schema-invalid ones refused, ``Allow`` on 405s, and authentication. It must come out clean, except
for what ``fuzz/schemathesis.toml`` and ``fuzz/hooks.py`` document: the 503s that are overload
answers, and the 422s on rules a JSON schema cannot state (rules between fields, or on state).
Derandomised by a fixed seed, so every run sends the same requests.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from service_testkit import settings_for_tests

from service.app import create_app
from tests.live_server import live_server

FUZZ = Path(__file__).parent / "fuzz"
MAX_EXAMPLES = 5
SEED = 1
KEY = "fuzz-key-0123456789"


@pytest.mark.slow
@pytest.mark.parametrize("api_keys", [(), (KEY,)], ids=["open", "api-keys"])
def test_schemathesis_finds_nothing_against_a_live_server(model, tmp_path, api_keys) -> None:
    app = create_app(settings_for_tests(warmup=False, api_keys=api_keys, data_dir=tmp_path), model=model)
    command = [
        str(Path(sys.executable).with_name("schemathesis")),
        "--config-file", str(FUZZ / "schemathesis.toml"),
        "run", "--checks", "all", "--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED),
        "--workers", "1", "--no-shrink", "--request-timeout", "60",
    ]  # fmt: skip
    if api_keys:
        command += ["--header", f"Authorization: Bearer {KEY}"]
    environment = {
        **os.environ,
        "SCHEMATHESIS_HOOKS": "hooks",
        "PYTHONPATH": os.pathsep.join([str(FUZZ), os.environ.get("PYTHONPATH", "")]),
    }
    with live_server(app) as base:
        result = subprocess.run(
            [*command, f"{base}/openapi.json"],
            cwd=tmp_path,  # schemathesis keeps its cache there
            env=environment,
            capture_output=True,
            text=True,
            timeout=600,
        )
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-12000:]
    assert "generated" in output and " passed" in output, output[-4000:]  # it ran, and found nothing

"""The Locust file compiles, defines a /plan and a /simulate user, and (if Locust is installed) imports."""

from __future__ import annotations

import ast
import importlib.util
import py_compile
from pathlib import Path

import pytest

LOCUSTFILE = Path(__file__).parents[3] / "tools" / "loadtest" / "locustfile.py"


def test_locustfile_compiles_and_defines_both_users() -> None:
    py_compile.compile(str(LOCUSTFILE), doraise=True)
    tree = ast.parse(LOCUSTFILE.read_text())
    users = {node.name for node in tree.body if isinstance(node, ast.ClassDef)
             and any(getattr(base, "id", None) == "HttpUser" for base in node.bases)}  # fmt: skip
    assert users == {"Planner", "Simulator"}
    source = LOCUSTFILE.read_text()
    for path in ('"/plan"', '"/simulate"', 'f"/simulate/{job_id}"', 'f"/simulate/{job_id}/video"'):
        assert path in source


@pytest.mark.skipif(importlib.util.find_spec("locust") is None, reason="locust is not installed")
def test_locustfile_imports_with_locust(monkeypatch) -> None:
    monkeypatch.setenv("WORLDDRIVE_LOCUST_SCENES", "1")
    spec = importlib.util.spec_from_file_location("worlddrive_locustfile", LOCUSTFILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.WORKLOAD.plan and module.Planner.weight > module.Simulator.weight

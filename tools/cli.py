"""The tools' sub-commands: ``worlddrive bench model|parity|plan|simulate|simulate-faults|load-memory``,
``loadtest``."""

from __future__ import annotations

from typing import Any

from tools.bench import faults, load_memory, model, parity, plan, simulate
from tools.loadtest import cli as loadtest_cli


def register(cli: Any) -> None:
    """Add every tool's commands to the ``worlddrive`` command line."""
    for module in (model, parity, plan, simulate, faults, load_memory, loadtest_cli):
        module.register(cli)

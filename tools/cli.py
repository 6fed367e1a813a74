"""The tools' sub-commands: ``worlddrive bench model|parity|plan|simulate|simulate-faults|load-memory|
stream-history``, ``loadtest``, ``drive``."""

from __future__ import annotations

from typing import Any

from tools.bench import faults, load_memory, model, parity, plan, simulate, streams
from tools.loadtest import cli as loadtest_cli
from tools.loadtest import drive


def register(cli: Any) -> None:
    """Add every tool's commands to the ``worlddrive`` command line."""
    for module in (model, parity, plan, simulate, faults, load_memory, streams, loadtest_cli, drive):
        module.register(cli)

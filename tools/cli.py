"""The tools' sub-commands: ``worlddrive bench model|parity|plan|simulate|simulate-faults|stream-history``,
``loadtest``, ``drive``."""

from __future__ import annotations

from typing import Any

from tools.bench import faults, model, parity, plan, simulate, streams
from tools.loadtest import cli as loadtest_cli
from tools.loadtest import drive


def register(cli: Any) -> None:
    """Add every tool's commands to the ``worlddrive`` command line."""
    for module in (model, parity, plan, simulate, faults, streams, loadtest_cli, drive):
        module.register(cli)

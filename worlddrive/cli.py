"""The ``worlddrive`` command line.

Each part of the project registers its own sub-commands: a module listed in ``COMMAND_MODULES``
exposes ``register(cli: CommandLine)``, adds its parsers there and imports anything heavy only
inside its handlers, so ``worlddrive --help`` stays fast. Handlers receive the parsed
``argparse.Namespace`` and return an exit code (or None for 0).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

# Modules that add sub-commands, in the order they appear in --help.
COMMAND_MODULES: tuple[str, ...] = (
    "model.evaluation.cli",  # eval baselines|plan|world-model|planner-heads, bench data
    "model.training.cli",  # train vae|world-model|planner|rewarder|all
    "model.export.cli",  # export
    "model.convert.cli",  # convert authors
    "service.cli",  # serve
    "worker.cli",  # worker
)
# Benchmarks and load tests: in a source checkout, not in the service image (which omits tools/).
TOOLS_MODULE = "tools.cli"  # bench model|plan|simulate|simulate-faults, loadtest

# Command groups: `worlddrive <group> <command>`.
GROUPS: dict[str, str] = {
    "bench": "latency and throughput benchmarks",
    "convert": "convert other releases' weights into checkpoints",
    "eval": "evaluation on the procedural benchmark",
    "train": "training phases of the curriculum",
}


class CommandLine:
    """The root parser plus its groups, handed to every module's ``register``."""

    def __init__(self) -> None:
        self.parser = argparse.ArgumentParser(
            prog="worlddrive", description="WorldDrive: world-model planning, served."
        )
        self._root = self.parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}
        for name, help_text in GROUPS.items():
            group_parser = self._root.add_parser(name, help=help_text)
            self._groups[name] = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            group_parser.set_defaults(handler=_print_help(group_parser))

    def add_command(
        self,
        name: str,
        help: str,
        handler: Callable[[argparse.Namespace], int | None],
        group: str | None = None,
    ) -> argparse.ArgumentParser:
        """Add ``worlddrive [group] name``; returns its parser for the caller's arguments."""
        if group is not None and group not in self._groups:
            raise ValueError(f"unknown command group {group!r}; expected one of {sorted(self._groups)}")
        subparsers = self._root if group is None else self._groups[group]
        parser = subparsers.add_parser(name, help=help, description=help)
        parser.set_defaults(handler=handler)
        return parser


def _print_help(parser: argparse.ArgumentParser) -> Callable[[argparse.Namespace], int]:
    def handler(_: argparse.Namespace) -> int:
        parser.print_help()
        return 2

    return handler


def build_cli() -> CommandLine:
    """Build the parser with every available module's commands."""
    cli = CommandLine()
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(cli)
    try:
        tools = importlib.import_module(TOOLS_MODULE)
    except ModuleNotFoundError as error:
        if error.name is None or not TOOLS_MODULE.startswith(error.name):
            raise  # a broken import inside the tools is an error, not a missing package
    else:
        tools.register(cli)
    return cli


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``worlddrive`` console script."""
    cli = build_cli()
    args = cli.parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        cli.parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except Exception as error:
        # A bad --checkpoint / --init / --compare directory: name it, without a traceback. (Looked up
        # lazily: the CLI does not import torch until a command needs it.)
        checkpoint = sys.modules.get("model.checkpoint")
        if checkpoint is not None and isinstance(error, checkpoint.CheckpointError):
            print(f"worlddrive: {error}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

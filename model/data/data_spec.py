"""The ``--data`` value (``DataSpec``) and its argparse type, without heavy imports: the command
line's parsers are built from this module; ``model.data.sources`` opens the data."""

from __future__ import annotations

import argparse
import hashlib
from dataclasses import dataclass
from pathlib import Path

PROCEDURAL_SPLITS = ("train", "val", "test", "hard")
KINDS = ("procedural", "navsim", "nuscenes")
DEFAULT_TRAIN_SPLIT = {"procedural": "train", "navsim": "navtrain", "nuscenes": "train"}
DEFAULT_TEST_SPLIT = {"procedural": "test", "navsim": "navtest", "nuscenes": "val"}


@dataclass(frozen=True)
class DataSpec:
    """A parsed ``--data`` value."""

    kind: str = "procedural"
    root: str | None = None

    def __str__(self) -> str:
        return self.kind if self.root is None else f"{self.kind}:{self.root}"

    @property
    def key(self) -> str:
        if self.kind == "procedural":
            return "procedural"
        digest = hashlib.sha1(str(Path(self.root or ".").resolve()).encode()).hexdigest()[:10]
        return f"{self.kind}-{digest}"

    @property
    def scoreable(self) -> bool:
        """Whether its samples carry maps for the PDM scorer."""
        return self.kind in ("procedural", "navsim")

    def check_split(self, split: str) -> None:
        if self.kind == "procedural" and split not in PROCEDURAL_SPLITS:
            raise ValueError(
                f"--split {split!r}: the procedural benchmark has {', '.join(PROCEDURAL_SPLITS)}"
            )


def parse_data(text: str) -> DataSpec:
    """``procedural``, ``navsim:ROOT`` or ``nuscenes:ROOT`` (argparse type)."""
    kind, sep, root = text.partition(":")
    if kind not in KINDS or (kind == "procedural") == bool(sep):
        raise argparse.ArgumentTypeError(f"expected procedural, navsim:ROOT or nuscenes:ROOT, got {text!r}")
    if kind != "procedural" and not root:
        raise argparse.ArgumentTypeError(f"{kind}: needs a root directory ({kind}:ROOT)")
    return DataSpec(kind, root or None)


def as_spec(data: DataSpec | str | None) -> DataSpec:
    if data is None:
        return DataSpec()
    if isinstance(data, DataSpec):
        return data
    try:
        return parse_data(data)
    except argparse.ArgumentTypeError as error:
        raise ValueError(str(error)) from error


def add_data_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data",
        type=parse_data,
        default=DataSpec(),
        metavar="procedural|navsim:ROOT|nuscenes:ROOT",
        help="where the samples come from (default procedural; docs/data.md has the on-disk layouts)",
    )

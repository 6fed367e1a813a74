"""Fixtures of the plan-runtime tests: the shipped checkpoint (real weights) and one export of it per
runtime, made once per session into a temporary directory."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from model.export import parity
from model.worlddrive import WorldDrive

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "worlddrive-cpu"


@pytest.fixture(autouse=True, scope="module")
def single_torch_thread() -> Iterator[None]:
    """One intra-op thread (see tests/model/conftest.py: spinning threads on a shared 2-core machine)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def shipped() -> WorldDrive:
    return WorldDrive.from_pretrained(SHIPPED)


@pytest.fixture(scope="session")
def export_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="session")
def scenes(shipped: WorldDrive) -> tuple[torch.Tensor, torch.Tensor]:
    """Three test scenes of the benchmark, as the service prepares them."""
    return parity.scene_inputs(shipped, 3)

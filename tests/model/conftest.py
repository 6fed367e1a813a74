from collections.abc import Iterator

import pytest
import torch

from model.worlddrive import WorldDrive


@pytest.fixture(autouse=True, scope="module")
def single_torch_thread() -> Iterator[None]:
    """One intra-op thread for these tests: on a shared 2-core machine two spinning OpenMP threads per
    process slow the small CPU-preset kernels down by an order of magnitude. Restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def cpu_model() -> WorldDrive:
    return WorldDrive.from_preset("cpu", seed=0)


@pytest.fixture()
def plan_inputs(cpu_model: WorldDrive) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    height, width = cpu_model.planner_image_size
    frames = torch.rand(3, 4, 3, height, width, generator=generator) * 2 - 1
    ego = torch.randn(3, 8, generator=generator)
    return frames, ego

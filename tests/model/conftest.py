import pytest
import torch

from model.worlddrive import WorldDrive


@pytest.fixture(scope="session")
def cpu_model() -> WorldDrive:
    torch.set_num_threads(2)
    return WorldDrive.from_preset("cpu", seed=0)


@pytest.fixture()
def plan_inputs(cpu_model: WorldDrive) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    height, width = cpu_model.planner_image_size
    frames = torch.rand(3, 4, 3, height, width, generator=generator) * 2 - 1
    ego = torch.randn(3, 8, generator=generator)
    return frames, ego

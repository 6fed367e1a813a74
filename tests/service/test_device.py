"""WORLDDRIVE_DEVICE: validated by the settings; CUDA where torch sees none is an error naming the
setting (the command lines: tests/service/test_device_cli.py)."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from worlddrive.loading import DeviceUnavailable, resolve_device
from worlddrive.settings import Settings


@pytest.mark.parametrize("value", ["cpu", "cuda", "cuda:0", "cuda:3", " CUDA:1 "])
def test_good_device_values_are_accepted(value):
    assert Settings(device=value).device == value.strip().lower()


@pytest.mark.parametrize("value", ["gpu", "cuda:", "cuda:x", "mps", "cuda:0,1", ""])
def test_bad_device_values_are_a_settings_error_naming_the_setting(value):
    with pytest.raises(ValidationError, match="WORLDDRIVE_DEVICE must be cpu, cuda or cuda:N"):
        Settings(device=value)


def test_cpu_only_runtimes_and_cuda_only_compile_are_refused():
    with pytest.raises(ValidationError, match="WORLDDRIVE_PLAN_RUNTIME=onnxruntime runs on the CPU only"):
        Settings(device="cuda", plan_runtime="onnxruntime")
    with pytest.raises(ValidationError, match="WORLDDRIVE_SIMULATION_DECODE_RUNTIME=openvino"):
        Settings(device="cuda:0", simulation_decode_runtime="openvino")
    with pytest.raises(ValidationError, match="WORLDDRIVE_PLAN_COMPILE=true needs WORLDDRIVE_DEVICE=cuda"):
        Settings(plan_compile=True)
    assert Settings(device="cuda", plan_runtime="auto", plan_compile=True).plan_compile


def test_cpu_resolves_and_cuda_without_cuda_raises():
    assert resolve_device("cpu") == torch.device("cpu")
    if torch.cuda.is_available():
        with pytest.raises(DeviceUnavailable, match="CUDA device"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")
    else:
        with pytest.raises(DeviceUnavailable, match=r"WORLDDRIVE_DEVICE=cuda:1 .*is_available\(\) is false"):
            resolve_device("cuda:1")

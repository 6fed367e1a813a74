"""`worlddrive serve` and `worlddrive worker` stop at start-up, naming WORLDDRIVE_DEVICE, when it
asks for CUDA where torch sees none or holds a bad value: never a silent CPU fall-back."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")


def _run(args: list[str], tmp_path, **env: str) -> subprocess.CompletedProcess[str]:
    environment = {**os.environ, "WORLDDRIVE_DATA_DIR": str(tmp_path), **env}
    command = [sys.executable, "-m", "worlddrive.cli", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, env=environment)


@NO_CUDA
@pytest.mark.parametrize(
    ("args", "env"),
    [
        (["serve", "--port", "0", "--device", "cuda"], {}),
        (["worker", "--queue-url", "sqlite:///{tmp}/jobs.db"], {"WORLDDRIVE_DEVICE": "cuda"}),
    ],
)
def test_serve_and_worker_refuse_cuda_where_there_is_none(args, env, tmp_path):
    done = _run([arg.format(tmp=tmp_path) for arg in args], tmp_path, **env)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "WORLDDRIVE_DEVICE=cuda" in done.stderr and "is_available() is false" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("command", ["serve", "worker"])
def test_serve_and_worker_report_a_bad_device_value(command, tmp_path):
    done = _run(
        [command, "--port", "0"] if command == "serve" else [command], tmp_path, WORLDDRIVE_DEVICE="gpu"
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert (
        "invalid settings" in done.stderr and "WORLDDRIVE_DEVICE must be cpu, cuda or cuda:N" in done.stderr
    )

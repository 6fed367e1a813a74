"""The OpenVINO plan runtime: the ONNX stages (:mod:`model.export.onnx`) converted to OpenVINO IR.

Conversion keeps fp32 weights (``compress_to_fp16=False``; OpenVINO's default would halve them) and
the CPU plugin is told ``INFERENCE_PRECISION_HINT=f32``: its default on CPUs with AMX or AVX512-BF16
is bf16, which would make the plans depend on the CPU. Devices are a list too (``["CPU"]``; a GPU
build lists ``"GPU"`` first), the first that compiles is used.

An ``InferRequest`` serves one call at a time, so each calling thread gets its own (the compiled
model is shared); several /plan workers then run side by side.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.export.onnx import INPUT_NAMES, export_onnx, onnx_file
from model.export.stages import STAGE_NAMES
from model.planner import PlannerOutput
from model.worlddrive import WorldDrive


def runtime_version() -> str:
    """The installed OpenVINO version (ImportError when it is not installed)."""
    import openvino

    return str(openvino.get_version())


def default_devices(device: torch.device) -> list[str]:
    return ["GPU", "CPU"] if device.type == "cuda" else ["CPU"]


def ir_file(directory: Path, stage: str) -> Path:
    return directory / f"{stage}.xml"


def convert_onnx(onnx_directory: Path, directory: Path) -> dict[str, Path]:
    """Convert the ONNX stages in ``onnx_directory`` to IR (``<stage>.xml`` / ``.bin``) in ``directory``."""
    import openvino

    directory.mkdir(parents=True, exist_ok=True)
    paths = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in STAGE_NAMES:
            converted = openvino.convert_model(str(onnx_file(onnx_directory, name)))
            openvino.save_model(converted, str(ir_file(directory, name)), compress_to_fp16=False)
            paths[name] = ir_file(directory, name)
    return paths


def export_openvino(model: WorldDrive, directory: Path, onnx_directory: Path) -> dict[str, Path]:
    """Export the ONNX stages into ``onnx_directory`` and convert them into ``directory``."""
    runtime_version()  # ImportError before the export's work when OpenVINO is not installed
    export_onnx(model, onnx_directory)
    return convert_onnx(onnx_directory, directory)


class OpenVINOStages:
    """The three stages compiled by OpenVINO for the first device of ``devices`` that compiles."""

    def __init__(self, directory: Path, threads: int, devices: Sequence[str]) -> None:
        import openvino

        core = openvino.Core()
        errors = []
        for device in devices:
            config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY"}
            if device == "CPU":
                config.update(
                    {
                        "INFERENCE_NUM_THREADS": max(1, int(threads)),
                        "INFERENCE_PRECISION_HINT": "f32",
                        "NUM_STREAMS": 1,
                        # Pinning threads to cores hurts where the cores are shared with other processes.
                        "ENABLE_CPU_PINNING": False,
                    }
                )
            try:
                self.compiled = {
                    name: core.compile_model(core.read_model(str(ir_file(directory, name))), device, config)
                    for name in STAGE_NAMES
                }
            except RuntimeError as error:
                errors.append(f"{device}: {error}")
                continue
            self.device = device
            break
        else:
            raise RuntimeError("OpenVINO compiled on none of " + "; ".join(errors))
        self._local = threading.local()

    def _requests(self) -> dict[str, Any]:
        requests = getattr(self._local, "requests", None)
        if requests is None:
            requests = {name: compiled.create_infer_request() for name, compiled in self.compiled.items()}
            self._local.requests = requests
        return requests

    def _run(self, stage: str, tensors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        request = self._requests()[stage]
        feed = {
            name: tensor.detach().to("cpu", torch.float32).contiguous().numpy()
            for name, tensor in zip(INPUT_NAMES[stage], tensors, strict=True)
        }
        request.infer(feed)
        count = len(self.compiled[stage].outputs)
        # Copied: the request reuses its output buffers on the next call.
        return [torch.from_numpy(np.array(request.get_output_tensor(i).data)) for i in range(count)]

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self._run("encoders", (frames,))[0]

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        return PlannerOutput(*self._run("planner", (adapted, ego_status)))

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        return self._run("rewarder", (visual_tokens, anchors, offsets))[0]

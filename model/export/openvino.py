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

from model.export.onnx import export_onnx, onnx_file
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


def compile_ir(path: Path, threads: int, devices: Sequence[str]) -> tuple[Any, str]:
    """``path`` (IR) compiled for the first of ``devices`` that compiles it: (compiled model, device)."""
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
            return core.compile_model(core.read_model(str(path)), device, config), device
        except RuntimeError as error:
            errors.append(f"{device}: {error}")
    raise RuntimeError(f"OpenVINO compiled {path.name} on none of " + "; ".join(errors))


class SingleGraph:
    """A compiled model as a callable of tensors -> its outputs (one output: that tensor). Each
    calling thread gets its own ``InferRequest`` (one serves one call at a time)."""

    def __init__(self, compiled: tuple[Any, str], device: torch.device) -> None:
        self.compiled, self.device_name = compiled
        self.outputs = len(self.compiled.outputs)
        self.torch_device = device
        self._local = threading.local()

    def run(self, tensors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        request = getattr(self._local, "request", None)
        if request is None:
            request = self._local.request = self.compiled.create_infer_request()
        request.infer([t.detach().to("cpu", torch.float32).contiguous().numpy() for t in tensors])
        # Copied: the request reuses its output buffers on the next call.
        return [torch.from_numpy(np.array(request.get_output_tensor(i).data)) for i in range(self.outputs)]

    def __call__(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.run(tensors)[0].to(self.torch_device)


class OpenVINOStages:
    """The three stages compiled by OpenVINO for the first device of ``devices`` that compiles."""

    def __init__(self, directory: Path, threads: int, devices: Sequence[str]) -> None:
        self.graphs = {}
        for name in STAGE_NAMES:
            compiled = compile_ir(ir_file(directory, name), threads, devices)
            self.graphs[name] = SingleGraph(compiled, torch.device("cpu"))
            devices = [compiled[1]]  # every stage on the device the first one compiled for
        self.device = devices[0]

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.graphs["encoders"].run((frames,))[0]

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        return PlannerOutput(*self.graphs["planner"].run((adapted, ego_status)))

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        return self.graphs["rewarder"].run((visual_tokens, anchors, offsets))[0]

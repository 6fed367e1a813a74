"""ONNX export of the plan stages (:mod:`model.export.stages`) and the ONNX Runtime plan runtime.

Export: ``torch.onnx.export`` (the TorchScript-based exporter, opset 17) of each stage at fp32, with
the batch axis (and the rewarder's K) dynamic, so one graph serves every batch size. ONNX Runtime then
fuses the graph (``ORT_ENABLE_ALL``: conv + activation, GELU, LayerNorm, attention pieces) at load.
The model is exported from its fp32 definition whatever autocast the model is set to: these graphs
are compared with eager fp32 (:mod:`model.export.parity`).

Execution providers are a list, tried in order (ONNX Runtime's own rule): on CPU
``["CPUExecutionProvider"]``; a CUDA or TensorRT build lists ``TensorrtExecutionProvider`` /
``CUDAExecutionProvider`` first (:func:`default_providers`). Only providers the installed build has are
passed on.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.export.manifest import ONNX_OPSET
from model.export.stages import PLANNER_OUTPUTS, STAGE_NAMES, build_stages, example_inputs, fp32
from model.planner import PlannerOutput
from model.worlddrive import WorldDrive

INPUT_NAMES = {
    "encoders": ("frames",),
    "planner": ("adapted", "ego_status"),
    "rewarder": ("visual_tokens", "anchors", "offsets"),
}
OUTPUT_NAMES = {"encoders": ("adapted",), "planner": PLANNER_OUTPUTS, "rewarder": ("rewards",)}
DYNAMIC_AXES = {
    "encoders": {"frames": {0: "batch"}, "adapted": {0: "batch"}},
    "planner": {
        "adapted": {0: "batch"},
        "ego_status": {0: "batch"},
        **{name: {0: "batch"} for name in PLANNER_OUTPUTS},
    },
    "rewarder": {
        "visual_tokens": {0: "batch"},
        "anchors": {0: "batch", 1: "k"},
        "offsets": {0: "batch", 1: "k"},
        "rewards": {0: "batch", 1: "k"},
    },
}


def onnx_file(directory: Path, stage: str) -> Path:
    return directory / f"{stage}.onnx"


def export_onnx(model: WorldDrive, directory: Path) -> dict[str, Path]:
    """Write ``<stage>.onnx`` for the three stages into ``directory``; returns their paths.

    Traced at batch 2 and K = 2 (not 1: a size-1 axis can be folded into a constant by the tracer),
    with those axes marked dynamic.
    """
    import onnx  # the checker; imported here so the torch and TorchScript runtimes never need it

    directory.mkdir(parents=True, exist_ok=True)
    stages = build_stages(model)
    inputs = example_inputs(model, batch=2, k=2)
    paths = {}
    with fp32(model), torch.no_grad(), warnings.catch_warnings():
        # The tracer's notes (Python bools of sizes, the legacy exporter's deprecation) are expected here.
        warnings.simplefilter("ignore")
        for name in STAGE_NAMES:
            path = onnx_file(directory, name)
            torch.onnx.export(
                stages[name],
                inputs[name],
                str(path),
                dynamo=False,
                opset_version=ONNX_OPSET,
                input_names=list(INPUT_NAMES[name]),
                output_names=list(OUTPUT_NAMES[name]),
                dynamic_axes=DYNAMIC_AXES[name],
                do_constant_folding=True,
            )
            onnx.checker.check_model(str(path), full_check=True)  # a malformed graph fails here, not at load
            paths[name] = path
    return paths


def runtime_version() -> str:
    """The installed ONNX Runtime version (ImportError when it is not installed)."""
    import onnxruntime

    return str(onnxruntime.__version__)


def default_providers(device: torch.device) -> list[str]:
    """Execution providers to try, best first, among those the installed build offers."""
    import onnxruntime

    wanted = ["CPUExecutionProvider"]
    if device.type == "cuda":
        wanted = ["TensorrtExecutionProvider", "CUDAExecutionProvider", *wanted]
    available = set(onnxruntime.get_available_providers())
    return [name for name in wanted if name in available]


def session(path: Path, threads: int, providers: Sequence[str], spinning: bool = False) -> Any:
    """An ONNX Runtime session of ``path`` with every graph optimisation, ``threads`` intra-op threads."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    options.intra_op_num_threads = max(1, int(threads))
    options.inter_op_num_threads = 1
    # Spinning worker threads take a core from everything else on a shared or busy machine (the
    # service's OMP_WAIT_POLICY=PASSIVE rule for torch, applied here too).
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    options.log_severity_level = 3
    return onnxruntime.InferenceSession(str(path), options, providers=list(providers))


class OnnxRuntimeStages:
    """The three stages as ONNX Runtime sessions. ``run`` is thread-safe (ONNX Runtime's rule) and
    releases the GIL, so several /plan workers share one set of sessions."""

    def __init__(
        self, directory: Path, threads: int, providers: Sequence[str], spinning: bool = False
    ) -> None:
        self.providers = list(providers)
        self.sessions = {
            name: session(onnx_file(directory, name), threads, self.providers, spinning)
            for name in STAGE_NAMES
        }

    @staticmethod
    def _feed(names: Sequence[str], tensors: Sequence[torch.Tensor]) -> dict[str, np.ndarray]:
        return {
            name: tensor.detach().to("cpu", torch.float32).contiguous().numpy()
            for name, tensor in zip(names, tensors, strict=True)
        }

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        (adapted,) = self.sessions["encoders"].run(None, self._feed(INPUT_NAMES["encoders"], (frames,)))
        return torch.from_numpy(adapted)

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        outputs = self.sessions["planner"].run(
            None, self._feed(INPUT_NAMES["planner"], (adapted, ego_status))
        )
        return PlannerOutput(*(torch.from_numpy(value) for value in outputs))

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        feed = self._feed(INPUT_NAMES["rewarder"], (visual_tokens, anchors, offsets))
        (rewards,) = self.sessions["rewarder"].run(None, feed)
        return torch.from_numpy(rewards)

"""Plan runtimes: what runs ``WorldDrive.plan``'s three networks, and how one is chosen.

| name | encoders and planner | rewarder | precision |
|---|---|---|---|
| ``torch`` | eager PyTorch | eager | the model's (``set_autocast``) |
| ``torchscript`` | ``torch.jit`` graphs per batch size (:mod:`model.plan_graphs`) | eager | the model's |
| ``onnxruntime`` | ONNX Runtime sessions (:mod:`model.export.onnx`), any batch size | ONNX Runtime | fp32 |
| ``openvino`` | OpenVINO compiled models (:mod:`model.export.openvino`), any batch size | OpenVINO | fp32 |

Top-k selection and the ``selected`` rule stay in PyTorch for every runtime. A runtime is attached
with :func:`attach` (``model.plan_runtime``); ``set_autocast`` and ``train()`` detach it, as they
drop the TorchScript graphs.

Exported runtimes load their graphs from an export directory (:mod:`model.export.manifest`), made
or rebuilt here when it is missing or stale. Execution providers (ONNX Runtime) and devices
(OpenVINO) are lists per runtime (``providers``), so a CUDA or TensorRT provider slots in by name.

Choosing (:func:`choose_runtime`, ``auto``): every candidate is built; one that is not installed or
fails to load is skipped with the reason; one whose plans differ from eager PyTorch on a few
benchmark scenes (:mod:`model.export.parity`) is skipped with the reason; the rest are timed,
interleaved, on this machine at this thread count, and the fastest median serves. Nothing about
the CPU is assumed: the measurement decides, so the choice holds on any machine.
"""

from __future__ import annotations

import logging
import shutil
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

from model.export import manifest
from model.export import onnx as onnx_export
from model.export import openvino as openvino_export
from model.export.parity import check_parity, reference_inputs
from model.plan_graphs import PlanGraphs
from model.planner import PlannerOutput
from model.types import EGO_STATUS_DIM, NUM_HISTORY_FRAMES
from model.worlddrive import WorldDrive

log = logging.getLogger(__name__)

RUNTIMES = ("torch", "torchscript", "onnxruntime", "openvino")
STAGE_ORDER = ("encoders", "planner", "rewarder")
TIMED_STAGES = (*STAGE_ORDER, "total")
# A per-stage mix of runtimes serves only if its predicted total is this much below the best single one.
MIX_GAIN = 0.05
EXPORTED = ("onnxruntime", "openvino")


class StageRunner(Protocol):
    """What ``WorldDrive.plan`` calls for its three networks."""

    def encode(self, frames: torch.Tensor) -> torch.Tensor: ...

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput: ...

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor: ...


class PlanRuntime:
    """A named :class:`StageRunner` bound to one model. ``covers(batch)``: whether it runs that many
    rows (else ``plan`` falls back to eager for that call)."""

    name = "torch"

    def __init__(self, model: WorldDrive) -> None:
        self.model = model

    def covers(self, batch: int) -> bool:
        return True

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.model.encode_history(frames)

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        return self.model.run_planner(adapted, ego_status)

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        with self.model._autocast():
            tokens = self.model.candidate_encoder.encode_candidates(anchors, offsets)
            return self.model.rewarder(visual_tokens, tokens).rewards

    @property
    def precision(self) -> str:
        """fp32, or bf16 when the model runs under bf16 autocast (what parity compares against)."""
        return "bf16" if self.model.network_bf16 or self.model.vae_bf16 else "fp32"

    def describe(self) -> dict[str, Any]:
        """What it is, for logs and ``/info``."""
        return {"name": self.name, "precision": self.precision}


class TorchScriptRuntime(PlanRuntime):
    """Encoders and planner as TorchScript graphs traced for ``batch_sizes``; the rewarder eager."""

    name = "torchscript"

    def __init__(self, model: WorldDrive, batch_sizes: Iterable[int]) -> None:
        super().__init__(model)
        self.graphs = PlanGraphs(model, "encode_history", "run_planner")
        height, width = model.planner_image_size
        self.graphs.trace_batch_sizes(batch_sizes, (NUM_HISTORY_FRAMES, 3, height, width), EGO_STATUS_DIM)

    def covers(self, batch: int) -> bool:
        return self.graphs.covers(batch)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.graphs.encode(frames)

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        return self.graphs.plan(adapted, ego_status)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "batch_sizes": self.graphs.batch_sizes}


class ExportedRuntime(PlanRuntime):
    """A runtime on exported fp32 graphs: ``stages`` is an ONNX Runtime or OpenVINO stage set."""

    def __init__(self, model: WorldDrive, name: str, stages: StageRunner, info: dict[str, Any]) -> None:
        super().__init__(model)
        self.name = name
        self.stages = stages
        self.info = info

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.stages.encode(frames).to(self.model.device)

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        out = self.stages.plan(adapted, ego_status)
        device = self.model.device
        return PlannerOutput(*(getattr(out, name).to(device) for name in out.__dataclass_fields__))

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        return self.stages.reward(visual_tokens, anchors, offsets).to(self.model.device)

    @property
    def precision(self) -> str:
        return "fp32"

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "precision": "fp32", **self.info}


# ----------------------------------------------------------------------------- exports
def _version(runtime: str) -> str:
    if runtime == "onnxruntime":
        return onnx_export.runtime_version()
    if runtime == "openvino":
        return openvino_export.runtime_version()
    raise ValueError(f"{runtime!r} is not an exported runtime; expected one of {EXPORTED}")


@dataclass(frozen=True)
class ExportResult:
    """An export directory that passed :func:`model.export.manifest.check_export`."""

    runtime: str
    directory: Path
    rebuilt: bool
    reason: str  # why it was rebuilt, or "valid"


def ensure_export(
    model: WorldDrive, runtime: str, root: Path, weights: str | None = None, force: bool = False
) -> ExportResult:
    """The valid export of ``model`` for ``runtime`` under ``root/<runtime>``, exported (or re-exported,
    when stale or corrupt, or ``force``) first if needed. ImportError if the runtime is not installed."""
    version = _version(runtime)
    directory = Path(root) / runtime
    key = manifest.export_key(model, runtime, version, weights)
    check = manifest.check_export(directory, key)
    if check.valid and not force:
        return ExportResult(runtime, directory, rebuilt=False, reason="valid")
    reason = "forced" if check.valid else check.reason
    log.info("exporting the plan graphs for %s into %s: %s", runtime, directory, reason)
    staging = manifest.staging_directory(directory)
    try:
        if runtime == "onnxruntime":
            onnx_export.export_onnx(model, staging)
        elif (source := _valid_onnx_export(model, Path(root), key["weights_sha256"])) is not None:
            openvino_export.convert_onnx(source, staging)
        else:
            scratch = manifest.staging_directory(directory.with_name(".onnx-for-openvino"))
            try:
                openvino_export.export_openvino(model, staging, scratch)
            finally:
                _remove(scratch)
        manifest.write_manifest(staging, key, {"exported": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        manifest.publish(staging, directory, key)
    except BaseException:
        _remove(staging)
        raise
    check = manifest.check_export(directory, key)
    if not check.valid:
        raise RuntimeError(f"export of {runtime} into {directory} did not verify: {check.reason}")
    return ExportResult(runtime, directory, rebuilt=True, reason=reason)


def _valid_onnx_export(model: WorldDrive, root: Path, weights: str) -> Path | None:
    """The ONNX Runtime export beside an OpenVINO one, if it is valid for these weights (its ONNX
    files are then converted instead of exporting the model a second time)."""
    try:
        key = manifest.export_key(model, "onnxruntime", onnx_export.runtime_version(), weights)
    except ImportError:
        return None
    directory = root / "onnxruntime"
    return directory if manifest.check_export(directory, key).valid else None


def _remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


# ----------------------------------------------------------------------------- building
def build_runtime(
    model: WorldDrive,
    name: str,
    *,
    batch_sizes: Sequence[int] = (1,),
    threads: int | None = None,
    export_root: Path | None = None,
    providers: Sequence[str] | None = None,
    weights: str | None = None,
) -> PlanRuntime:
    """The runtime ``name`` for ``model`` (exported graphs under ``export_root``, made if needed).

    ``threads``: intra-op threads of an exported runtime (default: torch's). ``providers``: ONNX
    Runtime execution providers or OpenVINO devices, best first (default: per device, see
    :func:`model.export.onnx.default_providers`). Raises ImportError when the runtime is not installed,
    and whatever it raises when its graphs do not load.
    """
    if name not in RUNTIMES:
        raise ValueError(f"unknown plan runtime {name!r}; expected one of {', '.join(RUNTIMES)}")
    if name == "torch":
        return PlanRuntime(model)
    if name == "torchscript":
        return TorchScriptRuntime(model, batch_sizes)
    if export_root is None:
        raise ValueError(f"the {name} runtime needs an export directory (export_root)")
    threads = torch.get_num_threads() if threads is None else int(threads)
    result = ensure_export(model, name, export_root, weights)
    info: dict[str, Any] = {
        "version": _version(name),
        "export": str(result.directory),
        "export_rebuilt": result.rebuilt,
        "threads": threads,
    }
    if name == "onnxruntime":
        chosen = list(providers) if providers else onnx_export.default_providers(model.device)
        ort_stages = onnx_export.OnnxRuntimeStages(result.directory, threads, chosen)
        info["providers"] = ort_stages.sessions["encoders"].get_providers()
        stages: StageRunner = ort_stages
    else:
        chosen = list(providers) if providers else openvino_export.default_devices(model.device)
        ov_stages = openvino_export.OpenVINOStages(result.directory, threads, chosen)
        info["providers"] = [ov_stages.device]
        stages = ov_stages
    return ExportedRuntime(model, name, stages, info)


def attach(model: WorldDrive, runtime: PlanRuntime | None) -> None:
    """Serve ``model.plan`` with ``runtime`` (None: the model's own eager / TorchScript path)."""
    if runtime is not None and runtime.model is not model:
        raise ValueError("the runtime was built for another model")
    model.plan_runtime = runtime


# ----------------------------------------------------------------------------- choosing
RUNTIME_SETTINGS = ("auto", *RUNTIMES)


def candidates_for(setting: str, torchscript: bool = True) -> list[str]:
    """The candidates of a runtime setting: ``auto`` is every runtime (TorchScript only when
    ``torchscript`` allows it), a name is that runtime alone. :func:`choose_runtime` adds ``torch``
    as the fallback either way."""
    if setting == "auto":
        return [name for name in RUNTIMES if torchscript or name != "torchscript"]
    if setting not in RUNTIMES:
        raise ValueError(f"unknown plan runtime {setting!r}; expected one of {', '.join(RUNTIME_SETTINGS)}")
    return [setting]


@dataclass
class CandidateReport:
    """One candidate of :func:`choose_runtime`: ``status`` is chosen, ok, missing, failed_load or
    failed_parity; ``reason`` says why it was skipped (or chosen)."""

    name: str
    status: str
    reason: str = ""
    median_ms: float | None = None
    parity: dict[str, Any] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class RuntimeChoice:
    runtime: PlanRuntime
    candidates: list[CandidateReport]

    @property
    def name(self) -> str:
        return self.runtime.name

    def summary(self) -> str:
        """One line for the start-up log: the choice and why, every candidate's outcome."""
        parts = []
        for c in self.candidates:
            timing = f" {c.median_ms:.2f} ms" if c.median_ms is not None else ""
            parts.append(f"{c.name}: {c.status}{timing}" + (f" ({c.reason})" if c.reason else ""))
        return f"plan runtime {self.name}; " + "; ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return {
            "runtime": self.name,
            "describe": self.runtime.describe(),
            "candidates": [asdict(c) for c in self.candidates],
        }


def time_runtimes(
    model: WorldDrive,
    runtimes: Sequence[PlanRuntime],
    frames: torch.Tensor,
    ego: torch.Tensor,
    k: int,
    rounds: int = 7,
    warmup: int = 2,
) -> list[dict[str, float]]:
    """Median wall milliseconds per stage (``encoders``, ``planner``, ``rewarder``, ``total``) of
    ``model.plan`` with each runtime, the runtimes interleaved call by call, so load that comes and
    goes on a shared machine falls on all of them alike."""
    previous = model.plan_runtime
    samples: list[dict[str, list[float]]] = [{stage: [] for stage in TIMED_STAGES} for _ in runtimes]
    try:
        for round_index in range(warmup + rounds):
            for index, runtime in enumerate(runtimes):
                model.plan_runtime = runtime
                timing = model.plan(frames, ego, k=k).timing_ms
                if round_index >= warmup:
                    for stage in TIMED_STAGES:
                        samples[index][stage].append(timing[stage])
    finally:
        model.plan_runtime = previous
    return [{stage: statistics.median(values) for stage, values in row.items()} for row in samples]


class MixedRuntime(PlanRuntime):
    """Each stage on the runtime that ran it fastest (all of one precision, each checked alone)."""

    name = "mixed"

    def __init__(self, model: WorldDrive, parts: dict[str, PlanRuntime]) -> None:
        super().__init__(model)
        self.parts = parts

    @property
    def precision(self) -> str:
        return self.parts["encoders"].precision

    def covers(self, batch: int) -> bool:
        return all(part.covers(batch) for part in self.parts.values())

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.parts["encoders"].encode(frames)

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        return self.parts["planner"].plan(adapted, ego_status)

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        return self.parts["rewarder"].reward(visual_tokens, anchors, offsets)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "precision": self.precision,
            "stages": {stage: part.describe() for stage, part in self.parts.items()},
        }


def _mix(
    model: WorldDrive, built: dict[str, PlanRuntime], timings: dict[str, dict[str, float]], best: str
) -> MixedRuntime | None:
    """The per-stage fastest runtimes of ``best``'s precision, if that saves at least MIX_GAIN of
    ``best``'s total; else None."""
    same = [name for name in timings if built[name].precision == built[best].precision]
    parts = {stage: min(same, key=lambda n: timings[n][stage]) for stage in STAGE_ORDER}
    if set(parts.values()) == {best}:
        return None
    predicted = timings[best]["total"] - sum(
        timings[best][stage] - timings[parts[stage]][stage] for stage in STAGE_ORDER
    )
    if predicted > (1 - MIX_GAIN) * timings[best]["total"]:
        return None
    return MixedRuntime(model, {stage: built[name] for stage, name in parts.items()})


def choose_runtime(
    model: WorldDrive,
    candidates: Sequence[str] = RUNTIMES,
    *,
    batch_sizes: Sequence[int] = (1,),
    threads: int | None = None,
    export_root: Path | None = None,
    providers: dict[str, Sequence[str]] | None = None,
    parity_scenes: int = 4,
    rounds: int = 7,
    allow_mix: bool = True,
    log_fn: Callable[[str], None] | None = None,
) -> RuntimeChoice:
    """Build, check and time ``candidates`` (see the module docstring); the fastest that passes serves.

    ``torch`` is always built (the reference, and the fallback when every candidate fails), but it is
    timed against the others only when it is one of ``candidates`` (``auto``): a runtime asked for by
    name serves whenever it passes, faster than torch or not. A single candidate is built and checked,
    not timed. With ``allow_mix``, when the stages' fastest
    runtimes differ and together beat the fastest single runtime by MIX_GAIN, that per-stage mix is
    checked for parity, timed against it and serves if it is faster (``mixed``).
    """
    names = list(dict.fromkeys(["torch", *candidates])) if "torch" not in candidates else list(candidates)
    reports: dict[str, CandidateReport] = {}
    built: dict[str, PlanRuntime] = {}
    frames, ego = reference_inputs(model, parity_scenes)
    k = model.config.topk
    weights = manifest.weights_digest(model) if any(n in EXPORTED for n in names) else None
    for name in names:
        try:
            runtime = build_runtime(
                model,
                name,
                batch_sizes=batch_sizes,
                threads=threads,
                export_root=export_root,
                providers=(providers or {}).get(name),
                weights=weights,
            )
        except ImportError as error:
            reports[name] = CandidateReport(name, "missing", f"not installed: {error}")
            continue
        except Exception as error:  # a runtime that fails to load is skipped, whatever the failure
            log.warning("plan runtime %s failed to load", name, exc_info=True)
            reports[name] = CandidateReport(name, "failed_load", f"{type(error).__name__}: {error}")
            continue
        if name != "torch":
            try:
                parity = check_parity(model, runtime, frames, ego, k=k)
            except Exception as error:
                log.warning("plan runtime %s failed while checked", name, exc_info=True)
                reports[name] = CandidateReport(name, "failed_load", f"{type(error).__name__}: {error}")
                continue
            if not parity.passed:
                reports[name] = CandidateReport(
                    name, "failed_parity", parity.reason(), parity=parity.summary(), info=runtime.describe()
                )
                continue
            reports[name] = CandidateReport(name, "ok", parity=parity.summary(), info=runtime.describe())
        else:
            reports[name] = CandidateReport(name, "ok", info=runtime.describe())
        built[name] = runtime
    # The candidates that passed; torch, added only as the fallback, competes only when asked for.
    passing = [name for name in built if name in candidates]
    if len(passing) > 1:
        batch = min(batch_sizes)
        timing_frames = frames[:1].expand(batch, -1, -1, -1, -1).contiguous()
        timing_ego = ego[:1].expand(batch, -1).contiguous()
        timed = time_runtimes(
            model, [built[n] for n in passing], timing_frames, timing_ego, k=k, rounds=rounds
        )
        timings = dict(zip(passing, timed, strict=True))
        for name, timing in timings.items():
            reports[name].median_ms = timing["total"]
            reports[name].info["stage_median_ms"] = timing
        best = min(passing, key=lambda n: timings[n]["total"])
        where = f"at batch {batch}, {torch.get_num_threads()} thread(s)"
        reports[best].reason = f"fastest median {where}"
        mixed = _mix(model, built, timings, best) if allow_mix else None
        if mixed is not None:
            parity = check_parity(model, mixed, frames, ego, k=k)
            (mixed_timing, best_timing) = time_runtimes(
                model, [mixed, built[best]], timing_frames, timing_ego, k=k, rounds=rounds
            )
            parts = ", ".join(f"{stage} on {part.name}" for stage, part in mixed.parts.items())
            report = CandidateReport(
                "mixed", "ok", parts, mixed_timing["total"], parity.summary(), mixed.describe()
            )
            if parity.passed and mixed_timing["total"] < best_timing["total"]:
                report.reason = (
                    f"{parts}: each stage on its fastest runtime {where}; re-timed side by side "
                    f"{mixed_timing['total']:.2f} ms against {best}'s {best_timing['total']:.2f} ms"
                )
                reports["mixed"], built["mixed"], best = report, mixed, "mixed"
                names.append("mixed")
    else:
        best = passing[0] if passing else "torch"
        if best not in built:  # unreachable in practice: eager PyTorch always builds
            built[best] = PlanRuntime(model)
            reports[best] = CandidateReport(best, "ok")
        reports[best].reason = (
            "the only candidate that passed" if passing else "the fallback: no candidate passed"
        )
    reports[best].status = "chosen"
    choice = RuntimeChoice(built[best], [reports[n] for n in names])
    (log_fn or log.info)(choice.summary())
    return choice

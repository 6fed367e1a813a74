"""FLOPs and bytes of the plan path's stages, and where each stage sits on the CPU's roofline.

FLOPs count the matrix work: convolutions, linear layers and attention (2 per multiply-add), read off
the eager fp32 stages (:mod:`model.export.stages`) with a dispatch mode, so every runtime is charged
the same work. Bytes count what those ops must at least read and write once (inputs, weights,
outputs): FLOPs / bytes is a stage's arithmetic intensity. A stage's attainable throughput is
``min(peak, intensity x bandwidth)`` (the roofline); the ratio of achieved to attainable says how
far from the machine's limit it runs, and the intensity says whether that limit is the arithmetic
or memory traffic.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from model.export.stages import build_stages, fp32
from model.planner import PlannerOutput, select_top_k
from model.worlddrive import WorldDrive

aten = torch.ops.aten


def _bytes(*tensors: Any) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if isinstance(t, torch.Tensor))


class _Counter(TorchDispatchMode):
    """FLOPs and minimum bytes of conv / matmul / attention ops."""

    def __init__(self) -> None:
        super().__init__()
        self.flops = 0
        self.bytes = 0
        self.by_op: dict[str, int] = {}
        self.conv_width_flops = 0.0  # sum of flops x min(in, out) channels, for the mean conv width

    def _add(self, name: str, flops: int, nbytes: int) -> None:
        self.flops += flops
        self.bytes += nbytes
        self.by_op[name] = self.by_op.get(name, 0) + flops

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001 - torch's signature
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func.overloadpacket
        if packet is aten.convolution:
            x, w = args[0], args[1]
            flops = 2 * out.numel() * w[0].numel()
            self._add("conv", flops, _bytes(x, w, out))
            self.conv_width_flops += flops * min(w.shape[0], w.shape[1] * int(args[8]))
        elif packet in (aten.addmm, aten.mm, aten.bmm, aten.baddbmm):
            a, b = (args[1], args[2]) if packet in (aten.addmm, aten.baddbmm) else (args[0], args[1])
            flops = 2 * out.numel() * a.shape[-1]
            self._add("matmul", flops, _bytes(a, b, out))
        elif "scaled_dot_product" in str(packet):
            q, k, v = args[0], args[1], args[2]
            flops = 2 * 2 * q.shape[:-1].numel() * k.shape[-2] * q.shape[-1]
            result = out[0] if isinstance(out, tuple) else out
            self._add("attention", flops, _bytes(q, k, v, result))
        return out


def stage_work(model: WorldDrive, batch: int = 1, k: int = 5) -> dict[str, dict[str, Any]]:
    """FLOPs, bytes and intensity of each stage for one plan call of ``batch`` rows and ``k`` candidates."""
    stages = build_stages(model)
    height, width = model.planner_image_size
    generator = torch.Generator().manual_seed(0)
    frames = torch.rand(batch, 4, 3, height, width, generator=generator) * 2 - 1
    ego = torch.randn(batch, 8, generator=generator)
    work: dict[str, dict[str, Any]] = {}
    counters = {name: _Counter() for name in ("encoders", "planner", "rewarder")}
    with fp32(model), torch.no_grad():
        # Twice, counting the second: the weight-only constants (padding chunk, anchor queries, first
        # decoder blocks) are computed on the first call and cached; they are no work of a plan call.
        for counted in (False, True):
            with counters["encoders"] if counted else contextlib.nullcontext():
                adapted = stages["encoders"](frames)
            with counters["planner"] if counted else contextlib.nullcontext():
                planner = PlannerOutput(*stages["planner"](adapted, ego))
            top = select_top_k(planner, model.anchors, k)
            with counters["rewarder"] if counted else contextlib.nullcontext():
                stages["rewarder"](planner.visual_tokens, top.anchors, top.offsets)
    for name, counter in counters.items():
        work[name] = {
            "flops": counter.flops,
            "bytes": counter.bytes,
            "intensity_flop_per_byte": counter.flops / max(1, counter.bytes),
            "by_op_flops": dict(counter.by_op),
            "conv_mean_channels": counter.conv_width_flops / counter.by_op["conv"]
            if counter.by_op.get("conv")
            else None,
        }
    total_flops = sum(w["flops"] for w in work.values())
    total_bytes = sum(w["bytes"] for w in work.values())
    work["total"] = {
        "flops": total_flops,
        "bytes": total_bytes,
        "intensity_flop_per_byte": total_flops / max(1, total_bytes),
        "by_op_flops": {},
        "conv_mean_channels": None,
    }
    return work


def roofline(
    work: dict[str, dict[str, Any]],
    stage_ms: dict[str, float],
    peak_gflops: float,
    bandwidth_gbs: float,
) -> dict[str, dict[str, float]]:
    """Per stage: achieved GFLOP/s (from its median milliseconds), the roofline's attainable GFLOP/s,
    and their ratios to the attainable and to the peak."""
    rows = {}
    for name, row in work.items():
        ms = stage_ms.get(name)
        if not ms:
            continue
        achieved = row["flops"] / (ms * 1e-3) / 1e9
        attainable = min(peak_gflops, row["intensity_flop_per_byte"] * bandwidth_gbs)
        rows[name] = {
            "achieved_gflops": achieved,
            "attainable_gflops": attainable,
            "of_attainable": achieved / attainable if attainable else 0.0,
            "of_peak": achieved / peak_gflops if peak_gflops else 0.0,
        }
    return rows


def furthest_from_peak(
    rows: dict[str, dict[str, float]], work: dict[str, dict[str, Any]], peak_gflops: float
) -> dict[str, Any]:
    """The stage with the lowest achieved / peak ratio, and why: memory- or arithmetic-bound by its
    intensity, its FLOP mix, and for convolutions their mean channel count (a GEMM with a handful of
    output channels cannot fill the vector registers, whatever the runtime)."""
    stages = {name: row for name, row in rows.items() if name != "total"}
    if not stages:
        return {}
    name = min(stages, key=lambda n: stages[n]["of_peak"])
    row, info = stages[name], work[name]
    memory_bound = row["attainable_gflops"] < peak_gflops
    share = {op: flops / max(1, info["flops"]) for op, flops in info["by_op_flops"].items()}
    parts = [
        f"{name} reaches {row['of_peak']:.1%} of the fp32 matmul peak and {row['of_attainable']:.1%} of "
        f"its roofline",
        f"intensity {info['intensity_flop_per_byte']:.1f} FLOP/byte: "
        + (
            "memory-bound (below the ridge point)"
            if memory_bound
            else "compute-bound (above the ridge point)"
        ),
        "FLOPs " + ", ".join(f"{op} {fraction:.0%}" for op, fraction in sorted(share.items())),
    ]
    if info.get("conv_mean_channels"):
        parts.append(
            f"its convolutions average {info['conv_mean_channels']:.0f} channels, so each is a GEMM too "
            "narrow for the vector units and the time goes to im2col, padding and the caches' concats"
        )
    return {"stage": name, "of_peak": row["of_peak"], "memory_bound": memory_bound, "why": "; ".join(parts)}

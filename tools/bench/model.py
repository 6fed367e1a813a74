"""``worlddrive bench model``: the paper's latency table (encoders / planner / rewarder / total).

Times ``WorldDrive.plan`` (VAE encode of the zero-padded history clip, adapter, planner over the
anchors, rewarder over K candidates) on random frames, reporting the median and p99 of each stage
over ``--runs`` calls after ``--warmup`` calls, as a text table or JSON (``--json``). Any preset,
any device (cpu, cuda); random weights unless ``--checkpoint`` is given.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from typing import Any

STAGES = ("encoders", "planner", "rewarder", "total")


def register(cli: Any) -> None:
    parser = cli.add_command(
        "model", "latency of the plan forward (encoders / planner / rewarder)", run, group="bench"
    )
    parser.add_argument("--preset", default="cpu", choices=("cpu", "paper"))
    parser.add_argument("--checkpoint", default=None, help="a checkpoint directory instead of random weights")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--k", type=int, default=5, help="rewarder candidates (paper: 5)")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    precision = parser.add_mutually_exclusive_group()
    precision.add_argument("--no-bf16", action="store_true", help="disable bf16 autocast")
    precision.add_argument(
        "--bf16",
        action="store_true",
        help="bf16 autocast on (what the service runs on CPUs with AMX or AVX512-BF16)",
    )
    parser.add_argument(
        "--torchscript",
        action="store_true",
        help="run the encoders and planner as TorchScript graphs, as the service does on CPU",
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile the planner and rewarder")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    position = (len(ordered) - 1) * q
    low = int(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def measure(
    model: Any, batch: int, k: int, runs: int, warmup: int, seed: int = 0
) -> dict[str, dict[str, float]]:
    """Per-stage median / p99 / mean wall milliseconds of ``model.plan`` over ``runs`` calls, plus the
    median process CPU milliseconds of a whole call (``total.cpu_median_ms``)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    height, width = model.planner_image_size
    frames = torch.rand(batch, 4, 3, height, width, generator=generator) * 2 - 1
    ego = torch.randn(batch, 8, generator=generator)
    for _ in range(warmup):
        model.plan(frames, ego, k=k)
    samples: dict[str, list[float]] = {stage: [] for stage in STAGES}
    cpu_ms: list[float] = []
    for _ in range(runs):
        cpu_start = time.process_time()
        timing = model.plan(frames, ego, k=k).timing_ms
        cpu_ms.append((time.process_time() - cpu_start) * 1e3)
        for stage in STAGES:
            samples[stage].append(timing[stage])
    stats = {
        stage: {
            "median_ms": statistics.median(values),
            "p99_ms": percentile(values, 0.99),
            "mean_ms": statistics.fmean(values),
        }
        for stage, values in samples.items()
    }
    # Process CPU time per call (all threads): steadier than wall time on a shared machine.
    stats["total"]["cpu_median_ms"] = statistics.median(cpu_ms)
    return stats


def run(args: argparse.Namespace) -> int:
    import torch

    from model.worlddrive import WorldDrive

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("bench model: CUDA is not available on this machine", file=sys.stderr)
        return 2
    if args.runs < 1 or args.batch < 1:
        print("bench model: --runs and --batch must be at least 1", file=sys.stderr)
        return 2
    if args.checkpoint:
        model = WorldDrive.from_pretrained(args.checkpoint, device=device)
    else:
        model = WorldDrive.from_preset(args.preset, seed=0, device=device)
    if args.no_bf16 or args.bf16:
        model.set_autocast(args.bf16)
    if args.torchscript:
        model.trace_plan([args.batch])
    if args.compile:
        model.compile_plan()
    stats = measure(model, args.batch, args.k, args.runs, args.warmup)
    report = {
        "preset": model.config.preset,
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "cpu",
        "threads": torch.get_num_threads(),
        "bf16": {"vae": model.vae_bf16, "networks": model.network_bf16},
        "compiled": bool(args.compile),
        "torchscript": model.plan_graphs is not None,
        "batch": args.batch,
        "k": args.k,
        "runs": args.runs,
        "planner_image_size": list(model.planner_image_size),
        "stages": stats,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"WorldDrive plan latency: preset={report['preset']} device={report['device']} batch={args.batch} "
        f"k={args.k} bf16(vae,networks)={model.vae_bf16},{model.network_bf16} compiled={report['compiled']} "
        f"torchscript={report['torchscript']} "
        f"threads={report['threads']} runs={args.runs}"
    )
    print(f"{'stage':<10} {'median ms':>10} {'p99 ms':>10} {'mean ms':>10}")
    for stage in STAGES:
        row = stats[stage]
        print(f"{stage:<10} {row['median_ms']:>10.2f} {row['p99_ms']:>10.2f} {row['mean_ms']:>10.2f}")
    print(f"(process CPU time per call, all threads: median {stats['total']['cpu_median_ms']:.2f} ms)")
    return 0

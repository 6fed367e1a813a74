"""``worlddrive bench model``: the paper's latency table (encoders / planner / rewarder / total).

Times ``WorldDrive.plan`` (VAE encode of the zero-padded history clip, adapter, planner over the
anchors, rewarder over K candidates) on random frames, reporting the median and p99 of each stage
over ``--runs`` calls after ``--warmup`` calls, as a text table or JSON (``--json``). Any preset,
any device (cpu, cuda); random weights unless ``--checkpoint`` is given.

``--runtime`` picks what runs the networks (:mod:`model.export.runtimes`); ``all`` times every
installed runtime in one run, call by call interleaved (so load that comes and goes on a shared
machine falls on each alike), and ``auto`` times the one the service would choose. Every report
carries the CPU model and flags, the thread count, the plan's FLOPs and each stage's achieved
GFLOP/s against this machine's measured matmul peak and memory bandwidth (a roofline,
:mod:`tools.bench.roofline`).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

STAGES = ("encoders", "planner", "rewarder", "total")
RUNTIME_CHOICES = ("torch", "torchscript", "onnxruntime", "openvino", "all", "auto")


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
    parser.add_argument("--threads", type=int, default=2, help="torch (and exported runtimes') CPU threads")
    precision = parser.add_mutually_exclusive_group()
    precision.add_argument("--no-bf16", action="store_true", help="disable bf16 autocast")
    precision.add_argument(
        "--bf16",
        action="store_true",
        help="bf16 autocast on (what the service runs on CPUs with AMX or AVX512-BF16)",
    )
    parser.add_argument(
        "--runtime",
        default=None,
        choices=RUNTIME_CHOICES,
        help="what runs the networks: one runtime, all of them side by side, or the service's auto choice "
        "(default torch)",
    )
    parser.add_argument(
        "--torchscript",
        action="store_true",
        help="the same as --runtime torchscript (the service's old default)",
    )
    parser.add_argument(
        "--export-dir",
        default=None,
        help="where exported graphs live (default: <checkpoint>/export, else a cache directory)",
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile the planner and rewarder")
    parser.add_argument("--no-roofline", action="store_true", help="skip the FLOP count and peak measurement")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    position = (len(ordered) - 1) * q
    low = int(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def _stats(samples: dict[str, list[float]], cpu_ms: list[float]) -> dict[str, dict[str, float]]:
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


def measure_runtimes(
    model: Any, runtimes: dict[str, Any], batch: int, k: int, runs: int, warmup: int, seed: int = 0
) -> dict[str, dict[str, dict[str, float]]]:
    """Per runtime (None: the model as it is), per stage, median / p99 / mean wall milliseconds of
    ``model.plan`` over ``runs`` calls, the runtimes interleaved call by call; plus the median process
    CPU milliseconds of a whole call (``total.cpu_median_ms``)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    height, width = model.planner_image_size
    frames = torch.rand(batch, 4, 3, height, width, generator=generator) * 2 - 1
    ego = torch.randn(batch, 8, generator=generator)
    previous = model.plan_runtime
    samples: dict[str, dict[str, list[float]]] = {name: {stage: [] for stage in STAGES} for name in runtimes}
    cpu_ms: dict[str, list[float]] = {name: [] for name in runtimes}
    try:
        for index in range(warmup + runs):
            for name, runtime in runtimes.items():
                if runtime is not None:
                    model.plan_runtime = runtime
                cpu_start = time.process_time()
                timing = model.plan(frames, ego, k=k).timing_ms
                if index < warmup:
                    continue
                cpu_ms[name].append((time.process_time() - cpu_start) * 1e3)
                for stage in STAGES:
                    samples[name][stage].append(timing[stage])
    finally:
        model.plan_runtime = previous
    return {name: _stats(samples[name], cpu_ms[name]) for name in runtimes}


def measure(
    model: Any, batch: int, k: int, runs: int, warmup: int, seed: int = 0
) -> dict[str, dict[str, float]]:
    """:func:`measure_runtimes` of the model as it is."""
    return measure_runtimes(model, {"model": None}, batch, k, runs, warmup, seed)["model"]


def _roofline(model: Any, args: argparse.Namespace, results: dict[str, dict]) -> dict[str, Any]:
    from tools.bench import machine, roofline

    work = roofline.stage_work(model, batch=args.batch, k=args.k)
    peaks = {
        "fp32_matmul_gflops": machine.matmul_peak_gflops("float32"),
        "bf16_matmul_gflops": machine.matmul_peak_gflops("bfloat16"),
        "memory_gbs": machine.memory_bandwidth_gbs(),
    }
    rows, furthest = {}, {}
    for name, result in results.items():
        if "stages" not in result:
            continue
        bf16 = result.get("precision") == "bf16"
        peak = peaks["bf16_matmul_gflops" if bf16 else "fp32_matmul_gflops"]
        medians = {stage: result["stages"][stage]["median_ms"] for stage in STAGES}
        rows[name] = roofline.roofline(work, medians, peak, peaks["memory_gbs"])
        furthest[name] = roofline.furthest_from_peak(rows[name], work, peak)
    return {"work": work, "peaks": peaks, "stages": rows, "furthest_from_peak": furthest}


def run(args: argparse.Namespace) -> int:
    import torch

    from model.export import manifest, runtimes
    from model.worlddrive import WorldDrive
    from tools.bench import machine

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("bench model: CUDA is not available on this machine", file=sys.stderr)
        return 2
    if args.runs < 1 or args.batch < 1:
        print("bench model: --runs and --batch must be at least 1", file=sys.stderr)
        return 2
    if args.runtime is not None and args.torchscript and args.runtime != "torchscript":
        print("bench model: --torchscript contradicts --runtime " + args.runtime, file=sys.stderr)
        return 2
    runtime_arg = args.runtime or ("torchscript" if args.torchscript else "torch")
    if args.checkpoint:
        model = WorldDrive.from_pretrained(args.checkpoint, device=device)
    else:
        model = WorldDrive.from_preset(args.preset, seed=0, device=device)
    if args.no_bf16 or args.bf16:
        model.set_autocast(args.bf16)
    if args.compile:
        model.compile_plan()
    names = list(runtimes.RUNTIMES) if runtime_arg in ("all", "auto") else [runtime_arg]
    export_root = None
    if any(name in runtimes.EXPORTED for name in names):
        weights = manifest.weights_digest(model)
        export_root = (
            Path(args.export_dir)
            if args.export_dir
            else manifest.default_export_root(model, args.checkpoint, weights)
        )
    results: dict[str, dict[str, Any]] = {}
    built: dict[str, Any] = {}
    chosen = None
    if runtime_arg == "auto":
        choice = runtimes.choose_runtime(
            model, names, batch_sizes=[args.batch], export_root=export_root, log_fn=lambda _: None
        )
        chosen = choice.name
        built[choice.name] = choice.runtime
        for candidate in choice.candidates:
            results[candidate.name] = {"status": candidate.status, "reason": candidate.reason}
    else:
        for name in names:
            try:
                built[name] = runtimes.build_runtime(
                    model, name, batch_sizes=[args.batch], export_root=export_root
                )
                results[name] = {"status": "ok", "reason": ""}
            except ImportError as error:
                results[name] = {"status": "missing", "reason": f"not installed: {error}"}
            except Exception as error:  # a runtime that fails to load is reported, not fatal
                results[name] = {"status": "failed_load", "reason": f"{type(error).__name__}: {error}"}
        if not built:
            print(f"bench model: no runtime could be built: {results}", file=sys.stderr)
            return 2
    stats = measure_runtimes(model, built, args.batch, args.k, args.runs, args.warmup)
    for name, runtime in built.items():
        results[name].update(stats=None, describe=runtime.describe())
        results[name]["stages"] = stats[name]
        results[name]["precision"] = runtime.precision
        del results[name]["stats"]
    main_name = chosen or next(iter(built))
    report = {
        "preset": model.config.preset,
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else machine.cpu_info()["model"] or platform.processor() or "cpu",
        "cpu": machine.cpu_info(),
        "threads": torch.get_num_threads(),
        "bf16": {"vae": model.vae_bf16, "networks": model.network_bf16},
        "compiled": bool(args.compile),
        "torchscript": main_name == "torchscript",
        "runtime": main_name,
        "batch": args.batch,
        "k": args.k,
        "runs": args.runs,
        "planner_image_size": list(model.planner_image_size),
        "stages": results[main_name]["stages"],
        "runtimes": results,
    }
    if not args.no_roofline and device.type == "cpu":
        report["roofline"] = _roofline(model, args, results)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print_report(report)
    return 0


def print_report(report: dict[str, Any]) -> None:
    from tools.bench import machine

    print(
        f"WorldDrive plan latency: preset={report['preset']} device={report['device']} "
        f"batch={report['batch']} k={report['k']} "
        f"bf16(vae,networks)={report['bf16']['vae']},{report['bf16']['networks']} "
        f"compiled={report['compiled']} runtime={report['runtime']} threads={report['threads']} "
        f"runs={report['runs']}"
    )
    print(machine.flags_line(report["cpu"]))
    header = f"{'runtime':<12} {'stage':<10} {'median ms':>10} {'p99 ms':>10} {'mean ms':>10}"
    roof = report.get("roofline")
    if roof:
        header += f" {'GFLOP/s':>9} {'of peak':>8}"
    print(header)
    for name, result in report["runtimes"].items():
        if "stages" not in result:
            print(f"{name:<12} {result['status']}: {result['reason']}")
            continue
        for stage in STAGES:
            row = result["stages"][stage]
            line = f"{name:<12} {stage:<10} " + " ".join(
                f"{row[key]:>10.2f}" for key in ("median_ms", "p99_ms", "mean_ms")
            )
            if roof and name in roof["stages"] and stage in roof["stages"][name]:
                cell = roof["stages"][name][stage]
                line += f" {cell['achieved_gflops']:>9.1f} {cell['of_peak']:>8.1%}"
            print(line)
        cpu = result["stages"]["total"]["cpu_median_ms"]
        status = f" [{result['status']}{': ' + result['reason'] if result['reason'] else ''}]"
        print(f"{name:<12} (process CPU time per call, all threads: median {cpu:.2f} ms){status}")
    if roof:
        work, peaks = roof["work"], roof["peaks"]
        print(
            "FLOPs per plan: "
            + ", ".join(f"{stage} {work[stage]['flops'] / 1e6:.1f} M" for stage in STAGES)
            + f"; measured peaks: fp32 matmul {peaks['fp32_matmul_gflops']:.0f} GFLOP/s, bf16 matmul "
            f"{peaks['bf16_matmul_gflops']:.0f} GFLOP/s, memory {peaks['memory_gbs']:.1f} GB/s"
        )
        for name, furthest in roof["furthest_from_peak"].items():
            if furthest:
                print(f"{name}: furthest from peak: {furthest['why']}")

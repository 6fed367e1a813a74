"""What a benchmark runs on: the CPU model and the flags that decide kernel choices, and the measured
ceilings (fp32 / bf16 matmul throughput, memory bandwidth) a roofline compares against.

Printed with every model benchmark, because timings from another CPU are not comparable: AMX and
AVX512-BF16 make bf16 matmuls several times faster, AVX-512 / AVX2 set the fp32 vector width.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import time
from pathlib import Path
from typing import Any

FLAGS = {"amx": "amx_tile", "avx512_bf16": "avx512_bf16", "avx512": "avx512f", "avx2": "avx2"}


def cpu_info() -> dict[str, Any]:
    """CPU model name, logical cores and the FLAGS (from /proc/cpuinfo where it exists)."""
    model, flags = platform.processor() or platform.machine(), set[str]()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model in ("", platform.machine(), platform.processor()):
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    return {
        "model": model,
        "logical_cores": os.cpu_count(),
        "flags": {name: flag in flags for name, flag in FLAGS.items()},
        "date": dt.date.today().isoformat(),
    }


def flags_line(info: dict[str, Any]) -> str:
    marks = " ".join(f"{name}={'yes' if on else 'no'}" for name, on in info["flags"].items())
    return f"CPU: {info['model']} ({info['logical_cores']} logical cores); {marks}; {info['date']}"


def matmul_peak_gflops(dtype: str = "float32", size: int = 1024, seconds: float = 0.4) -> float:
    """Best observed GFLOP/s of a square matmul at torch's current thread count (the practical
    ceiling of this CPU for the dtype; the best of several calls, so other load on the machine
    lowers it less)."""
    import torch

    torch_dtype = getattr(torch, dtype)
    a = torch.randn(size, size).to(torch_dtype)
    b = torch.randn(size, size).to(torch_dtype)
    flops = 2.0 * size**3
    best = float("inf")
    with torch.inference_mode():
        for _ in range(3):
            torch.mm(a, b)
        deadline = time.perf_counter() + seconds
        while time.perf_counter() < deadline:
            start = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - start)
    return flops / best / 1e9


def memory_bandwidth_gbs(megabytes: int = 256, seconds: float = 0.4) -> float:
    """Best observed GB/s of a large tensor copy (read + write counted)."""
    import torch

    source = torch.empty(megabytes * (1 << 20) // 4)
    target = torch.empty_like(source)
    best = float("inf")
    target.copy_(source)
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        start = time.perf_counter()
        target.copy_(source)
        best = min(best, time.perf_counter() - start)
    return 2 * source.numel() * 4 / best / 1e9

"""``worlddrive bench plan``: capacity and latency of ``POST /plan`` over HTTP, batching on vs off.

By default it starts two servers on 127.0.0.1, batching on and ``WORLDDRIVE_MAX_BATCH_SIZE=1``
(or benches ``--url``); with ``--variant``, one server per mode and variant (e.g. two plan
runtimes). Only one server is loaded at a time, and the servers' levels alternate, so on a shared
CPU whose load drifts all see the same conditions. For each server:

1. overhead: sequential requests (batch 1): client-side latency vs the server's model time;
2. capacity: the highest Poisson rate whose p99 stays within the budget, every non-200 answer
   counted as a miss (a geometric ramp, then bisection);
3. half capacity: p50/p90/p99/max, achieved rate and outcomes;
4. twice capacity: how fast the excess is refused (503) and the admitted requests' p99.

Load comes from the open-loop generator of ``worlddrive loadtest`` (``tools.loadtest.loadgen``,
latency from the intended send time) with one synthetic ``/plan`` body; the server's own view of
each level (mean batch size, how fast it answered its 503s and 200s) is read from ``/metrics``
before and after. Prints one table per step and, at the end, the whole result as JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from tools.loadtest.client import get, wait_ready
from tools.loadtest.loadgen import LevelResult, LoadGenerator, LoadSpec
from tools.loadtest.workload import synthetic_workload


@dataclass(frozen=True)
class BenchOptions:
    budget_ms: float = 53.0
    search_level_s: float = 6.0
    level_s: float = 20.0
    min_search_requests: int = 200  # a level lasts at least this many arrivals: its p99 is then its
    # second-worst answer, not the worst (with 60, one slow answer failed a level)
    min_level_requests: int = 300
    search_steps: int = 12
    confirm_misses: bool = True  # a missed level is run again; its rate fails only if both miss
    overhead_requests: int = 60
    k: int = 5
    frame_height: int = 256
    frame_width: int = 512
    seed: int = 0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def spawned_server(env_overrides: dict[str, str], log_path: str) -> Iterator[str]:
    """A ``worlddrive serve`` child process on a free local port; yields its base URL."""
    port = free_port()
    env = {**os.environ, **env_overrides}
    with open(log_path, "w") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "worlddrive.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        base = f"http://127.0.0.1:{port}"
        try:
            wait_ready(base)
            yield base
        finally:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _get_json(url: str) -> dict[str, Any]:
    return get(url).json()


def _metrics_text(base: str) -> str:
    return get(f"{base}/metrics").body.decode()


def _metric_sum_count(text: str, name: str) -> tuple[float, float]:
    """Sum and count of a Prometheus histogram in an exposition ``text``."""
    values = {}
    for line in text.splitlines():
        if line.startswith(f"{name}_sum ") or line.startswith(f"{name}_count "):
            key, value = line.split()
            values[key.rsplit("_", 1)[1]] = float(value)
    return values.get("sum", 0.0), values.get("count", 0.0)


def _metric_buckets(text: str, name: str) -> dict[float, float]:
    """Cumulative bucket counts of a Prometheus histogram, by upper bound (``+Inf`` included)."""
    prefix = f'{name}_bucket{{le="'
    buckets = {}
    for line in text.splitlines():
        if line.startswith(prefix):
            bound, _, value = line[len(prefix) :].partition('"} ')
            buckets[float(bound)] = float(value)
    return buckets


def bucket_fractions(
    before: dict[float, float], after: dict[float, float], bounds: dict[str, float]
) -> dict[str, Any]:
    """What one level added to a histogram, from two bucket reads: the count, and for each named
    bound the fraction at or under the largest bucket bound that does not exceed it."""
    count = after.get(math.inf, 0.0) - before.get(math.inf, 0.0)
    if not count:
        return {"count": 0}
    out: dict[str, Any] = {"count": int(count)}
    for name, bound in bounds.items():
        edge = max((b for b in after if b <= bound), default=None)
        added = 0.0 if edge is None else after[edge] - before.get(edge, 0.0)
        out[name] = round(added / count, 4)
    return out


def server_rejections(before: dict[float, float], after: dict[float, float]) -> dict[str, Any]:
    """The 503s of one level as the server timed them (handler entry to answer)."""
    return bucket_fractions(before, after, {"within_1ms": 0.001, "within_5ms": 0.005})


def measure_overhead(load: LoadGenerator, count: int) -> dict[str, float]:
    """Batch-1 latency decomposition: client end-to-end vs the server's model and stage timings."""
    samples = asyncio.run(load.run_sequential(count))
    ok = [s for s in samples if s.status == 200][5:]  # the first few warm the connection
    if not ok:
        return {"requests_ok": 0}
    timings = [json.loads(s.body)["timing_ms"] for s in ok]
    e2e = np.median([1000 * s.latency_s for s in ok])
    model = np.median([t["model"] for t in timings])
    return {
        "requests_ok": len(ok),
        "client_e2e_ms_p50": round(float(e2e), 2),
        "server_total_ms_p50": round(float(np.median([t["server_total"] for t in timings])), 2),
        "model_ms_p50": round(float(model), 2),
        "decode_ms_p50": round(float(np.median([t["decode"] for t in timings])), 2),
        "queue_wait_ms_p50": round(float(np.median([t["queue_wait"] for t in timings])), 2),
        "overhead_ms_p50": round(float(e2e - model), 2),
        "overhead_fraction_of_model": round(float((e2e - model) / model), 3),
    }


class CapacitySearch:
    """Highest offered rate whose SLO p99 (every non-200 a miss) stays within the budget: a geometric
    ramp up to the first miss (or down to the first pass), then bisection to within 8 %.

    With ``confirm_misses`` a missed level is run once more at the same rate, and the rate fails
    only if that run misses too. A level's p99 is its second-worst of 200 answers, so otherwise one
    stall of a shared machine ends the ramp, and repeated searches scatter widely.
    """

    def __init__(self, start_rps: float, options: BenchOptions) -> None:
        self.options = options
        self.rate: float | None = start_rps  # the next level to run; None when done
        self.passed: float | None = None
        self.failed: float | None = None
        self.levels: list[dict[str, Any]] = []
        self._confirming = False  # the next level reruns a miss

    @property
    def capacity(self) -> float:
        return self.passed or 0.0

    def record(self, result: LevelResult) -> dict[str, Any]:
        """Judge a level run at ``rate`` and choose the next rate; returns the level's summary."""
        assert self.rate is not None
        summary = result.plan.slo_summary(result.spec.duration_s)
        ok = result.plan.slo_percentile_ms(99) <= self.options.budget_ms
        summary["meets_slo"] = ok
        summary["confirming"] = self._confirming
        self.levels.append(summary)
        rate = self.rate
        out_of_steps = len(self.levels) >= self.options.search_steps
        if not ok and self.options.confirm_misses and not self._confirming and not out_of_steps:
            self._confirming = True  # same rate once more
            return summary
        self._confirming = False
        if ok:
            self.passed = rate
        else:
            self.failed = rate
        if out_of_steps:
            self.rate = None
        elif self.failed is None:
            self.rate = rate * 1.35
        elif self.passed is None:
            self.rate = rate / 1.6
        elif self.failed / self.passed < 1.08:
            self.rate = None
        else:
            self.rate = math.sqrt(self.passed * self.failed)
        return summary


def _level_line(label: str, s: dict[str, Any]) -> str:
    ok = s["ok_ms"]
    rej = s["rejected_at_admission_ms"]
    return (
        f"  {label:<8} offered {s['offered_rps']:7.2f}/s  ok {s['achieved_ok_rps']:7.2f}/s  "
        f"ok% {100 * s['ok_fraction']:6.2f}  p50 {ok['p50']!s:>7}  p90 {ok['p90']!s:>7}  "
        f"p99 {ok['p99']!s:>7}  "
        f"max {ok['max']!s:>7}  slo-p99 {s['slo_p99_ms']!s:>7}  503-at-once p99 {rej['p99']!s:>6}  "
        f"{s['outcomes']} {s['rejected_503_codes']}"
    )


@dataclass
class Target:
    """One server under test."""

    label: str
    base: str
    load: LoadGenerator
    info: dict[str, Any]
    search: CapacitySearch | None = None


def make_target(base: str, label: str, options: BenchOptions) -> Target:
    """A server at ``base``, its ``/info`` read, with a generator of the synthetic ``/plan`` body."""
    workload = synthetic_workload(options.k, options.frame_height, options.frame_width, options.seed)
    load = LoadGenerator(base, workload, headers={"Authorization": _auth_header()})
    return Target(label, base, load, _get_json(f"{base}/info"))


def plan_level(rate: float, duration_s: float, seed: int) -> LoadSpec:
    """A level of Poisson ``/plan`` arrivals only, each request waited for however long it takes."""
    return LoadSpec(plan_rate=rate, simulate_rate=0.0, duration_s=duration_s, timeout_s=None, seed=seed)


def bench_targets(targets: list[Target], options: BenchOptions) -> list[dict[str, Any]]:
    """Every step, with the servers' levels interleaved so they see the same (shared) machine."""
    results: dict[str, dict[str, Any]] = {}
    for target in targets:
        print(f"\n== {target.label}: {target.info['batching']}", flush=True)
        overhead = measure_overhead(target.load, options.overhead_requests)
        print(f"  batch-1 overhead: {overhead}", flush=True)
        exec_1 = float(target.info["batching"]["batch_exec_ms"].get("1", 30.0)) / 1000
        target.search = CapacitySearch(0.45 / max(exec_1, 1e-3), options)
        if overhead.get("client_e2e_ms_p50", math.inf) > options.budget_ms:
            print("  a lone request already misses the budget (model too slow here): no capacity search")
            target.search.rate = None
        results[target.label] = {
            "label": target.label,
            "batching": target.info["batching"],
            "overhead_batch1": overhead,
        }
        plan_runtime = (target.info.get("model") or {}).get("plan_runtime")
        if plan_runtime:  # the runtime the server chose, and each candidate's outcome and median
            results[target.label]["plan_runtime"] = {
                "runtime": plan_runtime["runtime"],
                "setting": plan_runtime.get("setting"),
                "candidates": {
                    c["name"]: {"status": c["status"], "median_ms": c["median_ms"]}
                    for c in plan_runtime["candidates"]
                },
            }
            print(f"  plan runtime: {results[target.label]['plan_runtime']}", flush=True)
    print("\n== capacity search (levels alternate between the servers)", flush=True)
    step = 0
    while any(t.search is not None and t.search.rate is not None for t in targets):
        for target in targets:
            search = target.search
            if search is None or search.rate is None:
                continue
            duration = max(options.search_level_s, options.min_search_requests / search.rate)
            level = asyncio.run(target.load.run(plan_level(search.rate, duration, options.seed + step)))
            print(_level_line(target.label, search.record(level)), flush=True)
        step += 1
    for target in targets:
        assert target.search is not None
        results[target.label]["capacity_rps"] = round(target.search.capacity, 2)
        results[target.label]["search"] = target.search.levels
        print(
            f"  {target.label}: capacity (p99 <= {options.budget_ms:g} ms, non-200 = miss) "
            f"{target.search.capacity:.2f} req/s",
            flush=True,
        )
    for name, factor, seconds in (
        ("half_capacity", 0.5, options.level_s),
        ("double_capacity", 2.0, options.level_s / 2),
    ):
        print(f"\n== {name.replace('_', ' ')}", flush=True)
        for target in targets:
            assert target.search is not None
            if target.search.capacity <= 0:
                continue
            rate = target.search.capacity * factor
            metrics_before = _metrics_text(target.base)
            duration = max(seconds, options.min_level_requests / rate)
            level = asyncio.run(target.load.run(plan_level(rate, duration, seed=101)))
            metrics_after = _metrics_text(target.base)
            summary = level.plan.slo_summary(duration)
            (sum_before, count_before), (sum_after, count_after) = (
                _metric_sum_count(t, "plan_batch_size") for t in (metrics_before, metrics_after)
            )
            batches = count_after - count_before
            summary["mean_batch_size"] = round((sum_after - sum_before) / batches, 2) if batches else None
            summary["server_503"] = server_rejections(
                _metric_buckets(metrics_before, "plan_rejected_duration_seconds"),
                _metric_buckets(metrics_after, "plan_rejected_duration_seconds"),
            )
            # The 200s as the server timed them: a gap to the client's view is time outside the
            # handler (HTTP, the event loop's backlog, the generator on the same CPU).
            summary["server_200"] = bucket_fractions(
                _metric_buckets(metrics_before, "plan_request_duration_seconds"),
                _metric_buckets(metrics_after, "plan_request_duration_seconds"),
                {"within_budget": options.budget_ms / 1000},
            )
            results[target.label][name] = summary
            print(_level_line(target.label, summary), flush=True)
    return [results[t.label] for t in targets]


def _auth_header() -> str:
    keys = os.environ.get("WORLDDRIVE_API_KEYS", "")
    first = next((key.strip() for key in keys.split(",") if key.strip()), "")
    return f"Bearer {first}" if first else "Bearer none"


def parse_variant(text: str) -> tuple[str, dict[str, str]]:
    """``LABEL:NAME=VALUE[,NAME=VALUE...]`` (``--variant``) -> (label, environment)."""
    label, sep, assignments = text.partition(":")
    if not sep or not label.strip():
        raise ValueError(f"--variant {text!r}: expected LABEL:NAME=VALUE[,NAME=VALUE...]")
    env = {}
    for item in filter(None, (part.strip() for part in assignments.split(","))):
        name, eq, value = item.partition("=")
        if not eq or not name:
            raise ValueError(f"--variant {text!r}: {item!r} is not NAME=VALUE")
        env[name] = value
    return label.strip(), env


def run(
    url: str | None,
    modes: list[str],
    options: BenchOptions,
    server_env: dict[str, str],
    variants: dict[str, dict[str, str]] | None = None,
) -> dict[str, Any]:
    """Bench ``url``, or spawn a server per mode ('on': the model's max batch, 'off': batch 1), and per
    variant (its environment on top of ``server_env``) when ``variants`` are given: every server's
    levels alternate, so the variants are compared on the same (shared) machine."""
    report: dict[str, Any] = {"options": options.__dict__, "machine": _machine(), "runs": []}
    if url is not None:
        report["runs"] = bench_targets([make_target(url.rstrip("/"), "given server", options)], options)
        return report
    with contextlib.ExitStack() as servers:
        targets = []
        for mode in modes:  # started one after the other: each warms up on a quiet(er) machine
            for variant, variant_env in (variants or {"": {}}).items():
                env = {
                    "WORLDDRIVE_LATENCY_BUDGET_MS": str(options.budget_ms),
                    # /plan alone: no simulation worker process, a throwaway job queue (--server-env
                    # overrides).
                    "WORLDDRIVE_SIMULATION_WORKER": "off",
                    "WORLDDRIVE_DATA_DIR": tempfile.mkdtemp(prefix="worlddrive-bench-"),
                    **server_env,
                    **variant_env,
                }
                if mode == "off":
                    env["WORLDDRIVE_MAX_BATCH_SIZE"] = "1"
                label = f"batching {mode}" + (f" {variant}" if variant else "")
                name = label.replace(" ", "-")
                log_path = os.path.join(tempfile.gettempdir(), f"worlddrive-bench-server-{name}.log")
                base = servers.enter_context(spawned_server(env, log_path))
                targets.append(make_target(base, label, options))
        report["runs"] = bench_targets(targets, options)
    runs = {r["label"]: r for r in report["runs"]}
    if "batching on" in runs and "batching off" in runs and runs["batching off"]["capacity_rps"]:
        report["capacity_ratio_on_vs_off"] = round(
            runs["batching on"]["capacity_rps"] / runs["batching off"]["capacity_rps"], 2
        )
    if variants and len(variants) > 1:
        first = next(iter(variants))
        report["capacity_ratio_vs_first_variant"] = {
            mode: {
                variant: round(runs[f"batching {mode} {variant}"]["capacity_rps"] / reference, 2)
                for variant in variants
            }
            for mode in modes
            if (reference := runs[f"batching {mode} {first}"]["capacity_rps"])
        }
    _print_summary(report)
    return report


def _machine() -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpus": os.cpu_count(),
        "load_average_at_start": load,
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _print_summary(report: dict[str, Any]) -> None:
    print("\n== summary", flush=True)
    width = max([14, *(len(run_["label"]) + 2 for run_ in report["runs"])])
    header = f"{'config':<{width}}{'capacity/s':>11}{'half: p50':>11}{'p90':>8}{'p99':>8}{'max':>8}{'ok%':>8}"
    header += f"{'2x: 503 p99*':>13}{'srv<=1ms**':>11}{'adm. p99':>10}{'srv<=slo***':>12}{'ok%':>8}"
    header += f"{'batch1 overhead':>17}"
    print(header)
    for run_ in report["runs"]:
        half = run_.get("half_capacity", {})
        double = run_.get("double_capacity", {})
        overhead = run_["overhead_batch1"].get("overhead_fraction_of_model")

        def g(d: dict, *keys: str) -> str:
            for key in keys:
                d = d.get(key, {}) if isinstance(d, dict) else {}
            return "-" if d in ({}, None) else str(d)

        print(
            f"{run_['label']:<{width}}{run_['capacity_rps']:>11}{g(half, 'ok_ms', 'p50'):>11}"
            f"{g(half, 'ok_ms', 'p90'):>8}{g(half, 'ok_ms', 'p99'):>8}{g(half, 'ok_ms', 'max'):>8}"
            f"{g(half, 'ok_fraction'):>8}{g(double, 'rejected_at_admission_ms', 'p99'):>13}"
            f"{g(double, 'server_503', 'within_1ms'):>11}{g(double, 'ok_ms', 'p99'):>10}"
            f"{g(double, 'server_200', 'within_budget'):>12}"
            f"{g(double, 'ok_fraction'):>8}"
            f"{overhead!s:>17}"
        )
    print(
        "* client-side p99 of the 503s refused for the queue or a predicted deadline miss "
        "(queue_full, deadline_unmeetable: at entry before the body is read, or at submit after decoding)"
    )
    print("** fraction of the level's 503s the server answered within 1 ms of handler entry")
    print("*** fraction of the level's 200s the server answered within the budget (handler entry to answer)")
    if "capacity_ratio_on_vs_off" in report:
        print(f"capacity ratio, batching on / off: {report['capacity_ratio_on_vs_off']}")
    if "capacity_ratio_vs_first_variant" in report:
        print(f"capacity ratio against the first variant: {report['capacity_ratio_vs_first_variant']}")


def register(cli: Any) -> None:
    """Add ``worlddrive bench plan``."""
    bench = cli.add_command(
        "plan",
        "open-loop Poisson load on POST /plan: capacity at p99 <= budget, latency at half capacity, "
        "overload answers, batching on vs off",
        _bench_plan,
        group="bench",
    )
    bench.add_argument("--url", default=None, help="bench this running server instead of starting servers")
    bench.add_argument("--modes", default="on,off", help="with no --url: batching modes to start, in order")
    bench.add_argument(
        "--budget-ms", type=float, default=53.0, help="the p99 target; started servers get it as their budget"
    )
    bench.add_argument("--level-seconds", type=float, default=20.0, help="duration of the half-capacity run")
    bench.add_argument(
        "--search-seconds", type=float, default=6.0, help="duration of each capacity-search level"
    )
    bench.add_argument("--search-steps", type=int, default=12, help="levels at most, reruns included")
    bench.add_argument(
        "--no-confirm-misses",
        dest="confirm_misses",
        action="store_false",
        help="end the ramp at the first missed level instead of running it once more",
    )
    bench.add_argument("--overhead-requests", type=int, default=60)
    bench.add_argument("--k", type=int, default=5)
    bench.add_argument("--frame-size", default="256x512", help="HxW of the JPEG frames sent")
    bench.add_argument("--json", default=None, help="also write the report here")
    bench.add_argument(
        "--server-env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="environment of the started servers (repeatable), e.g. WORLDDRIVE_TORCH_THREADS=1",
    )
    bench.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="LABEL:NAME=VALUE[,...]",
        help="with no --url: start one server per variant and mode, with this environment on top of "
        "--server-env, and alternate their levels (repeatable), e.g. --variant auto: "
        "--variant torchscript:WORLDDRIVE_PLAN_RUNTIME=torchscript",
    )


def _bench_plan(args: argparse.Namespace) -> int:
    height, width = (int(v) for v in args.frame_size.lower().split("x"))
    options = BenchOptions(
        budget_ms=args.budget_ms,
        search_level_s=args.search_seconds,
        level_s=args.level_seconds,
        search_steps=args.search_steps,
        confirm_misses=args.confirm_misses,
        overhead_requests=args.overhead_requests,
        k=args.k,
        frame_height=height,
        frame_width=width,
    )
    modes = [mode.strip() for mode in args.modes.split(",") if mode.strip()]
    server_env = dict(item.split("=", 1) for item in args.server_env)
    try:
        variants = dict(parse_variant(text) for text in args.variant)
    except ValueError as error:
        print(f"bench plan: {error}", file=sys.stderr)
        return 2
    if len(variants) != len(args.variant):
        print("bench plan: two --variant options have the same label", file=sys.stderr)
        return 2
    report = run(args.url, modes, options, server_env=server_env, variants=variants or None)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as handle:
            handle.write(text)
    return 0

"""``worlddrive loadtest``: a mixed ``/plan`` + ``/simulate`` open-loop load test against any base URL.

One level (``--plan-rate``/``--simulate-rate``) or a sweep over /plan rates (``--sweep 2,4,8``, the
/simulate rate held), after an optional discarded warm-up level. Bodies come from the procedural
benchmark's scenes; arrivals, timing and job following are ``tools.loadtest.loadgen``'s. Prints
Markdown tables and warns when the generator itself sent late; ``--out DIR`` writes
``DIR/loadtest.json`` (every number) and ``DIR/loadtest.png`` (latency vs offered load).
``--vehicles N`` is the fleet mode instead: N simulated vehicles driving closed-loop episodes over
HTTP at ``--hz`` (``tools.loadtest.drive``, also ``worlddrive drive``).
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import platform
import sys
from pathlib import Path
from typing import Any

from tools.loadtest.arrivals import ARRIVAL_PROCESSES


def _rates(text: str) -> list[float]:
    try:
        rates = [float(part) for part in text.split(",") if part.strip()]
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected comma-separated rates, got {text!r}") from error
    if not rates or any(rate < 0 for rate in rates):
        raise argparse.ArgumentTypeError("rates must be >= 0")
    return rates


def _size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 256x512, got {text!r}") from error
    return height, width


def register(cli: Any) -> None:
    """Add ``worlddrive loadtest``."""
    parser = cli.add_command(
        "loadtest",
        "open-loop load test: /plan + /simulate arrivals against a base URL, latency from intended send time",
        run_loadtest,
    )
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="base URL of the service")
    parser.add_argument("--plan-rate", type=float, default=2.0, help="/plan arrivals per second")
    parser.add_argument("--simulate-rate", type=float, default=0.1, help="/simulate arrivals per second")
    parser.add_argument("--sweep", type=_rates, help="comma-separated /plan rates, one level each")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of arrivals per level")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds of discarded load first")
    parser.add_argument("--arrivals", choices=ARRIVAL_PROCESSES, default="poisson")
    parser.add_argument("--timeout", type=float, default=10.0, help="per request, from intended send (s)")
    parser.add_argument("--job-timeout", type=float, default=300.0, help="per simulation job (s)")
    parser.add_argument("--poll-interval", type=float, default=0.5, help="job polling period (s)")
    parser.add_argument("--no-video", action="store_true", help="do not download finished videos")
    parser.add_argument("--scenes", type=int, default=4, help="procedural-benchmark test scenes to cycle")
    parser.add_argument("--k", type=int, default=5, help="candidates per /plan request")
    parser.add_argument("--steps", type=int, help="denoising steps per job (default: the server's)")
    parser.add_argument("--frame-size", type=_size, default=(256, 512), help="uploaded frame size HxW")
    parser.add_argument("--connections", type=int, default=512, help="most open connections")
    parser.add_argument("--api-key", help="sent as Authorization: Bearer <key>")
    parser.add_argument("--no-wait-ready", action="store_true", help="do not wait for GET /readyz first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="directory for loadtest.json and loadtest.png")
    parser.add_argument("--note", default="", help="free text stored in the report (machine, load, ...)")
    fleet = parser.add_argument_group(
        "fleet mode",
        "--vehicles N: N closed-loop vehicles instead of arrivals (as `worlddrive drive`); "
        "--duration is then each episode's length, --out DIR gets drive.json",
    )
    fleet.add_argument("--vehicles", type=int, help="fleet mode: vehicles driving at once")
    from tools.loadtest.drive import add_fleet_arguments

    add_fleet_arguments(fleet, duration_flag=False)


def _run_fleet(args: argparse.Namespace) -> int:
    """``--vehicles``: the fleet of ``worlddrive drive`` (tools.loadtest.drive)."""
    from tools.loadtest.drive import config_from, drive_and_report

    if args.vehicles < 1 or args.episodes < 1 or args.hz <= 0 or args.duration <= 0:
        print("--vehicles and --episodes must be >= 1, --hz and --duration > 0", file=sys.stderr)
        return 2
    return drive_and_report(config_from(args, args.duration), args.out / "drive.json" if args.out else None)


def run_loadtest(args: argparse.Namespace) -> int:
    from tools.loadtest.client import wait_ready
    from tools.loadtest.loadgen import LoadGenerator, LoadSpec
    from tools.loadtest.report import format_jobs_table, format_table, plot_sweep, write_json
    from tools.loadtest.workload import benchmark_workload

    if args.vehicles is not None:
        return _run_fleet(args)
    plan_rates = args.sweep or [args.plan_rate]
    if args.duration <= 0 or args.scenes < 1:
        print("--duration must be > 0 and --scenes >= 1", file=sys.stderr)
        return 2
    if not args.no_wait_ready:
        wait_ready(args.url.rstrip("/"))
    print(f"building {args.scenes} request bodies from the procedural benchmark ...", flush=True)
    height, width = args.frame_size
    workload = benchmark_workload(
        args.scenes, args.k, args.steps, frame_height=height, frame_width=width, seed=args.seed
    )
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    load = LoadGenerator(args.url, workload, headers, args.connections)

    def spec(plan_rate: float, duration: float, seed: int) -> LoadSpec:
        return LoadSpec(
            plan_rate=plan_rate,
            simulate_rate=args.simulate_rate,
            duration_s=duration,
            arrivals=args.arrivals,
            timeout_s=args.timeout,
            job_timeout_s=args.job_timeout,
            poll_interval_s=args.poll_interval,
            fetch_video=not args.no_video,
            seed=seed,
        )

    levels = []
    if args.warmup > 0:
        print(f"warm-up: {args.warmup:g} s at /plan {plan_rates[0]:g} rps (discarded)", flush=True)
        asyncio.run(load.run(spec(plan_rates[0], args.warmup, args.seed + 1000)))
    for index, rate in enumerate(plan_rates):
        print(
            f"level {index + 1}/{len(plan_rates)}: /plan {rate:g} rps, /simulate {args.simulate_rate:g} rps, "
            f"{args.arrivals}, {args.duration:g} s",
            flush=True,
        )
        result = asyncio.run(load.run(spec(rate, args.duration, args.seed + index)))
        summary = result.summary()
        levels.append(summary)
        if summary["generator"]["saturated"]:
            lag = summary["generator"]["send_lag_ms"]
            print(
                f"  WARNING: the generator fell behind (send lag p99 {lag['p99']} ms): "
                "latencies include its own delay",
                flush=True,
            )
    report = {
        "kind": "worlddrive-loadtest",
        "created_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "url": args.url,
        "note": args.note,
        "client": {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "node": platform.node(),
        },
        "options": {
            "arrivals": args.arrivals,
            "duration_s": args.duration,
            "warmup_s": args.warmup,
            "plan_rates": plan_rates,
            "simulate_rate": args.simulate_rate,
            "timeout_s": args.timeout,
            "job_timeout_s": args.job_timeout,
            "scenes": args.scenes,
            "k": args.k,
            "steps": args.steps,
            "frame_size": list(args.frame_size),
        },
        "levels": levels,
    }
    print("\nrequests (2xx latency from the intended send time, ms):")
    print(format_table(levels))
    if args.simulate_rate > 0:
        print("\nsimulation jobs:")
        print(format_jobs_table(levels))
    if args.out is not None:
        write_json(report, args.out / "loadtest.json")
        plot_sweep(levels, args.out / "loadtest.png")
        print(f"\nwrote {args.out / 'loadtest.json'} and {args.out / 'loadtest.png'}")
    return 0

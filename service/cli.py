"""``worlddrive serve`` and ``worlddrive bench plan`` (registered by ``worlddrive.cli``)."""

from __future__ import annotations

import argparse
import json
import os


def register(cli) -> None:
    serve = cli.add_command("serve", "run the HTTP service (one process that owns the model)", _serve)
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--log-level", default="info")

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


def _serve(args: argparse.Namespace) -> int:
    # Passive OpenMP waiting: idle torch threads sleep instead of spinning, so the event loop and the
    # decode threads get the (two, shared) cores between batches. Read by OpenMP at torch import.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import logging

    import uvicorn

    from service.app import create_app
    from service.request_ids import RequestIdFilter
    from service.settings import Settings

    logging.basicConfig(
        level=args.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s",
    )
    for handler in logging.getLogger().handlers:
        handler.addFilter(RequestIdFilter())
    settings = Settings()
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=int(settings.drain_timeout_s) or None,
    )
    uvicorn.Server(config).run()
    return 0


def _bench_plan(args: argparse.Namespace) -> int:
    from service.bench import BenchOptions, run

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
    report = run(args.url, modes, options, server_env=server_env)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as handle:
            handle.write(text)
    return 0

"""``worlddrive serve`` (registered by ``worlddrive.cli``). The app, uvicorn and torch are imported by
the handler only, so ``worlddrive --help`` stays fast."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from worlddrive.cli import CommandLine


def register(cli: CommandLine) -> None:
    serve = cli.add_command("serve", "run the HTTP service (one process that owns the model)", _serve)
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--log-level", default="info")
    serve.add_argument(
        "--device",
        help="torch device of the model: cpu, cuda or cuda:N (WORLDDRIVE_DEVICE; the embedded "
        "simulation worker uses it too)",
    )


def _serve(args: argparse.Namespace) -> int:
    # Passive OpenMP waiting: idle torch threads sleep instead of spinning, so the event loop and the
    # decode threads get the cores between batches. Read by OpenMP when torch is imported (below).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.device is not None:  # through the environment: the embedded worker inherits it
        os.environ["WORLDDRIVE_DEVICE"] = args.device
    import uvicorn
    from pydantic import ValidationError

    from service.app import create_app
    from service.request_ids import RequestIdFilter
    from worlddrive.loading import DeviceUnavailable, resolve_device
    from worlddrive.settings import Settings

    logging.basicConfig(
        level=args.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s",
    )
    for handler in logging.getLogger().handlers:
        handler.addFilter(RequestIdFilter())
    try:
        settings = Settings()
        resolve_device(settings.device)  # before anything starts: a clear error, not a CPU fall-back
    except ValidationError as error:
        print(f"worlddrive serve: invalid settings: {error}", file=sys.stderr)
        return 2
    except DeviceUnavailable as error:
        print(f"worlddrive serve: {error}", file=sys.stderr)
        return 2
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

"""``worlddrive serve`` (registered by ``worlddrive.cli``). The app, uvicorn and torch are imported by
the handler only, so ``worlddrive --help`` stays fast."""

from __future__ import annotations

import argparse
import logging
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from worlddrive.cli import CommandLine


def register(cli: CommandLine) -> None:
    serve = cli.add_command("serve", "run the HTTP service (one process that owns the model)", _serve)
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--log-level", default="info")


def _serve(args: argparse.Namespace) -> int:
    # Passive OpenMP waiting: idle torch threads sleep instead of spinning, so the event loop and the
    # decode threads get the cores between batches. Read by OpenMP when torch is imported (below).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import uvicorn

    from service.app import create_app
    from service.request_ids import RequestIdFilter
    from worlddrive.settings import Settings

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

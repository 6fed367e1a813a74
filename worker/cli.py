"""``worlddrive worker``: a standalone simulation worker.

Options default to the ``WORLDDRIVE_*`` settings both deployables share (``worlddrive/settings.py``),
so a worker started beside ``worlddrive serve`` uses the same queue, model and policy. Heavy imports
live in the handlers, so ``worlddrive --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported by the handlers only: pydantic-settings, torch and the model are slow
    from worker.loop import SimulationWorker
    from worlddrive.cli import CommandLine
    from worlddrive.settings import Settings


def register(cli: CommandLine) -> None:
    """Add the worker's commands to the ``worlddrive`` command line."""
    worker = cli.add_command(
        "worker",
        "run a simulation worker: claims batches of /simulate jobs and writes their videos",
        _worker,
    )
    _queue_arguments(worker)
    _model_arguments(worker)
    worker.add_argument(
        "--max-batch", type=int, help="jobs denoised as one batch (WORLDDRIVE_SIMULATION_MAX_BATCH)"
    )
    worker.add_argument("--threads", type=int, help="torch threads (WORLDDRIVE_SIMULATION_WORKER_THREADS)")
    worker.add_argument("--worker-id", help="consumer name (default host:pid:random)")
    worker.add_argument("--poll-interval-s", type=float, default=0.25, help="wait between empty claims")
    worker.add_argument(
        "--drain-timeout-s", type=float, help="on SIGTERM finish the batch only if it can end within this"
    )
    worker.add_argument(
        "--exit-with-parent", action="store_true", help="stop as on SIGTERM when the parent process dies"
    )


def _queue_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--queue-url", help="redis://... or sqlite:///path (WORLDDRIVE_QUEUE_URL)")
    parser.add_argument("--data-dir", help="SQLite database and videos (WORLDDRIVE_DATA_DIR)")
    parser.add_argument("--queue-key-prefix", help="Redis key prefix (WORLDDRIVE_QUEUE_KEY_PREFIX)")
    parser.add_argument("--lease-s", type=float, help="lease length (WORLDDRIVE_SIMULATION_LEASE_S)")
    parser.add_argument("--max-attempts", type=int, help="attempts cap (WORLDDRIVE_SIMULATION_MAX_ATTEMPTS)")
    parser.add_argument(
        "--retention-s", type=float, help="video retention (WORLDDRIVE_SIMULATION_RETENTION_S)"
    )


def _model_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="checkpoint directory (WORLDDRIVE_CHECKPOINT)")
    parser.add_argument(
        "--preset", help="preset of a random-init model when no checkpoint (WORLDDRIVE_PRESET)"
    )
    parser.add_argument("--seed", type=int, help="seed of that random-init model (WORLDDRIVE_SEED)")
    parser.add_argument("--device", help="torch device: cpu, cuda or cuda:N (WORLDDRIVE_DEVICE)")
    parser.add_argument(
        "--decode-runtime",
        choices=("auto", "torch", "onnxruntime", "openvino"),
        help="what runs the VAE decode (WORLDDRIVE_SIMULATION_DECODE_RUNTIME)",
    )
    parser.add_argument("--export-dir", help="export cache of the exported decoders (WORLDDRIVE_EXPORT_DIR)")


def _settings_with(args: argparse.Namespace) -> Settings:
    """The shared settings with the command line's overrides applied."""
    from worlddrive.settings import Settings

    overrides = {
        "queue_url": args.queue_url,
        "data_dir": args.data_dir,
        "queue_key_prefix": args.queue_key_prefix,
        "simulation_lease_s": args.lease_s,
        "simulation_max_attempts": args.max_attempts,
        "simulation_retention_s": args.retention_s,
        "checkpoint": args.checkpoint,
        "preset": args.preset,
        "seed": args.seed,
        "simulation_max_batch": args.max_batch,
        "simulation_worker_threads": args.threads,
        "simulation_drain_timeout_s": args.drain_timeout_s,
        "simulation_decode_runtime": args.decode_runtime,
        "export_dir": args.export_dir,
        "device": args.device,
    }
    return Settings(**{name: value for name, value in overrides.items() if value is not None})


def _worker(args: argparse.Namespace) -> int:
    import torch
    from pydantic import ValidationError

    from worker.loop import SimulationWorker, WorkerOptions
    from worker.queue import open_queue_from_settings
    from worker.runner import ModelRunner
    from worlddrive.loading import DeviceUnavailable, resolve_device, resolve_export_root

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = _settings_with(args)
        device = resolve_device(settings.device)  # CUDA asked for where there is none: stop here
    except ValidationError as error:
        print(f"worlddrive worker: invalid settings: {error}", file=sys.stderr)
        return 2
    except DeviceUnavailable as error:
        print(f"worlddrive worker: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(settings.simulation_worker_threads)
    queue = open_queue_from_settings(settings)
    checkpoint = settings.resolved_checkpoint()
    runner = ModelRunner.load(checkpoint, settings.preset, settings.seed, device)
    # The exported decoders run on the CPU only: a GPU worker decodes with PyTorch.
    decode_runtime = settings.simulation_decode_runtime if device.type == "cpu" else "torch"
    root = None if decode_runtime == "torch" else resolve_export_root(settings, runner.model, checkpoint)
    runner.choose_decode_runtime(decode_runtime, root)
    worker = SimulationWorker(
        queue,
        runner,
        args.worker_id,
        WorkerOptions(
            max_batch=settings.simulation_max_batch,
            poll_interval_s=args.poll_interval_s,
            drain_timeout_s=settings.simulation_drain_timeout_s,
        ),
    )
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: worker.request_stop())
    if args.exit_with_parent:
        _stop_when_orphaned(worker)
    logging.getLogger(__name__).info("worker %s ready", worker.worker_id)
    try:
        worker.run()
    finally:
        queue.close()
    return 0


def _stop_when_orphaned(worker: SimulationWorker) -> None:
    """Stop ``worker`` once its parent is gone (a service killed with SIGKILL cannot stop its child)."""
    parent = os.getppid()

    def watch() -> None:
        while not worker.stopping:
            if os.getppid() != parent:
                logging.getLogger(__name__).warning("parent process %d is gone; stopping", parent)
                worker.request_stop()
                return
            time.sleep(1.0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()

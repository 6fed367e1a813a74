"""``worlddrive export``: write the plan path's graphs for an exported runtime.

The model is imported inside the handler, so ``worlddrive --help`` stays cheap (the command-line
modules' rule).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

EXPORT_RUNTIMES = ("onnxruntime", "openvino")


def register(cli: Any) -> None:
    parser = cli.add_command(
        "export",
        "export the encoders, planner and rewarder as ONNX Runtime / OpenVINO graphs (manifest checked)",
        run,
    )
    parser.add_argument("--checkpoint", required=True, help="the checkpoint directory to export")
    parser.add_argument(
        "--runtime",
        action="append",
        choices=EXPORT_RUNTIMES,
        help="runtime to export for (repeatable; default: every installed one)",
    )
    parser.add_argument(
        "--out", default=None, help="export root (default: <checkpoint>/export, else a cache directory)"
    )
    parser.add_argument("--force", action="store_true", help="re-export even when the manifest is valid")
    parser.add_argument("--no-check", action="store_true", help="skip the parity check of the loaded graphs")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    from model.export import manifest, parity, runtimes
    from model.worlddrive import WorldDrive

    model = WorldDrive.from_pretrained(args.checkpoint)
    model.set_autocast(False)
    weights = manifest.weights_digest(model)
    root = Path(args.out) if args.out else manifest.default_export_root(model, args.checkpoint, weights)
    results: dict[str, dict[str, Any]] = {}
    failed = False
    for name in args.runtime or EXPORT_RUNTIMES:
        try:
            result = runtimes.ensure_export(model, name, root, weights, force=args.force)
        except ImportError as error:
            explicit = bool(args.runtime)
            failed |= explicit
            results[name] = {"status": "missing", "reason": f"not installed: {error}"}
            continue
        entry: dict[str, Any] = {
            "status": "exported" if result.rebuilt else "up to date",
            "directory": str(result.directory),
            "reason": result.reason,
        }
        if not args.no_check:
            runtime = runtimes.build_runtime(model, name, export_root=root, weights=weights)
            frames, ego = parity.reference_inputs(model, 4)
            report = parity.check_parity(model, runtime, frames, ego, k=model.config.topk)
            entry["parity"] = report.reason()
            failed |= not report.passed
        results[name] = entry
    if args.json:
        print(json.dumps({"root": str(root), "runtimes": results}, indent=2))
    else:
        for name, entry in results.items():
            where = f" in {entry['directory']}" if "directory" in entry else ""
            print(f"{name}: {entry['status']}{where} ({entry['reason']})")
            if "parity" in entry:
                print(f"{name}: {entry['parity']}")
    if failed:
        print("worlddrive export: failed (see above)", file=sys.stderr)
    return 1 if failed else 0

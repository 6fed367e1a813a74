"""``worlddrive bench parity``: every plan runtime against eager PyTorch on benchmark test scenes.

The rule is :mod:`model.export.parity`'s (trajectories within 1e-3 m, rewards within 1e-3, the same
``selected`` on at least 99 % of the scenes); each runtime's numbers and every disagreement are
printed, and the exit code is 1 when an installed runtime fails.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(cli: Any) -> None:
    parser = cli.add_command(
        "parity", "plan runtimes against eager PyTorch on the benchmark's test scenes", run, group="bench"
    )
    parser.add_argument("--checkpoint", default=None, help="a checkpoint directory instead of random weights")
    parser.add_argument("--preset", default="cpu", choices=("cpu", "paper"))
    parser.add_argument("--scenes", type=int, default=200, help="test scenes 0 .. N-1")
    parser.add_argument("--start", type=int, default=0, help="first test scene")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--batch", type=int, action="append", help="batch sizes to plan at (default 1 and 8)")
    parser.add_argument(
        "--runtime",
        action="append",
        choices=("torchscript", "onnxruntime", "openvino"),
        help="runtime to check (repeatable; default: all)",
    )
    parser.add_argument("--export-dir", default=None, help="exported graphs (default: beside the checkpoint)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    import torch

    from model.export import manifest, parity, runtimes
    from model.worlddrive import WorldDrive

    torch.set_num_threads(args.threads)
    if args.checkpoint:
        model = WorldDrive.from_pretrained(args.checkpoint)
    else:
        model = WorldDrive.from_preset(args.preset, seed=0)
    weights = manifest.weights_digest(model)
    root = (
        Path(args.export_dir)
        if args.export_dir
        else manifest.default_export_root(model, args.checkpoint, weights)
    )
    batch_sizes = sorted(set(args.batch or (1, 8)))
    frames, ego = parity.scene_inputs(model, args.scenes, start=args.start)
    scene_ids = list(range(args.start, args.start + args.scenes))
    reports: dict[str, Any] = {}
    failed = False
    for name in args.runtime or ("torchscript", "onnxruntime", "openvino"):
        try:
            runtime = runtimes.build_runtime(
                model, name, batch_sizes=batch_sizes, export_root=root, weights=weights
            )
        except ImportError as error:
            reports[name] = {"status": "missing", "reason": str(error)}
            continue
        report = parity.check_parity(
            model, runtime, frames, ego, k=args.k, batch_sizes=batch_sizes, scene_ids=scene_ids
        )
        failed |= not report.passed
        reports[name] = report.summary()
    if args.json:
        print(json.dumps({"scenes": args.scenes, "k": args.k, "runtimes": reports}, indent=2))
        return 1 if failed else 0
    print(
        f"parity with eager PyTorch: {args.scenes} test scenes from {args.start}, k={args.k}, "
        f"batch sizes {batch_sizes}"
    )
    print(f"{'runtime':<12} {'agree':>7} {'selected':>9} {'max traj m':>11} {'max reward':>11}  result")
    for name, report in reports.items():
        if "agreement" not in report:
            print(f"{name:<12} {report['status']}: {report['reason']}")
            continue
        print(
            f"{name:<12} {report['agreement']:>7.1%} {report['selected_agreement']:>9.1%} "
            f"{report['max_trajectory_diff_m']:>11.2e} {report['max_reward_diff']:>11.2e}  "
            + ("pass" if report["passed"] else "FAIL")
        )
        for item in report["disagreements"]:
            print(
                f"  scene {item['scene']}: selected {item['selected_eager']} eager vs "
                f"{item['selected_runtime']}, trajectory diff {item['trajectory_diff_m']:.2e} m, "
                f"reward diff {item['reward_diff']:.2e}, eager reward gap {item['eager_reward_gap']}"
            )
    return 1 if failed else 0

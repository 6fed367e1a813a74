"""``worlddrive convert authors``: the authors' released weights -> a checkpoint directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from worlddrive.cli import CommandLine


def register(cli: CommandLine) -> None:
    parser = cli.add_command(
        "authors",
        "convert the authors' released WorldDrive weights (TA-DWM .pkl, Lightning .ckpt) into a checkpoint",
        _convert_authors,
        group="convert",
    )
    parser.add_argument(
        "--tadwm-1024", required=True, type=Path, help="512x1024 TA-DWM .pkl (behind the planner)"
    )
    parser.add_argument(
        "--tadwm-512", required=True, type=Path, help="256x512 TA-DWM .pkl (simulation, targets)"
    )
    parser.add_argument(
        "--stage2", required=True, type=Path, help="worlddrive_stage2_train.ckpt (planner+rewarder)"
    )
    parser.add_argument("--stage1", type=Path, help="worlddrive_stage1_train.ckpt (optional: cross-checked)")
    parser.add_argument("--anchors", required=True, type=Path, help="trajectory_anchors_256.npy")
    parser.add_argument(
        "--cogvideox", required=True, type=Path, help="CogVideoX-2B directory (diffusers layout)"
    )
    parser.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    parser.add_argument(
        "--config",
        type=Path,
        help="a config.json of another architecture (default: the paper preset)",
    )
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="load containers with torch.load(weights_only=False) (runs their pickle: trusted files only)",
    )


def _convert_authors(args: argparse.Namespace) -> int:
    import json

    from model.convert.authors import AuthorsFiles, ConversionError, convert_authors
    from model.presets import WorldDriveConfig

    config = None
    if args.config is not None:
        data = json.loads(args.config.read_text())
        config = WorldDriveConfig.from_dict(data.get("config", data))
    files = AuthorsFiles(
        tadwm_1024=args.tadwm_1024,
        tadwm_512=args.tadwm_512,
        stage2=args.stage2,
        stage1=args.stage1,
        anchors=args.anchors,
        cogvideox=args.cogvideox,
    )
    try:
        convert_authors(files, args.out, config=config, trust_pickle=args.trust_pickle)
    except (ConversionError, FileNotFoundError) as error:
        print(f"error: {error}")
        return 2
    return 0

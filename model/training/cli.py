"""``worlddrive train vae|world-model|planner|rewarder|all``: the curriculum's phases.

Every train command runs unchanged under ``torchrun --nproc-per-node N`` (DDP: gloo on CPU, NCCL
on GPU). Heavy imports (torch, the training code) happen inside the handlers, so building the
command line stays cheap; the defaults shown come from the torch-free ``model.training.schedule``.
The evaluations of a trained checkpoint are ``worlddrive eval ...`` (``model.evaluation.cli``).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

from model.evaluation.cli import DEFAULT_CHECKPOINT
from model.training.schedule import PHASE_HELP, PHASES, phase_defaults

if TYPE_CHECKING:
    from worlddrive.cli import CommandLine  # the caller: worlddrive.cli.build_cli

DEFAULT_RUN_ROOT = "runs/curriculum"


def register(cli: CommandLine) -> None:
    defaults = phase_defaults()
    for phase, help_text in PHASE_HELP.items():
        parser = cli.add_command(phase, help_text, _train_phase(phase), group="train")
        _add_common(parser)
        steps, batch, lr = defaults[phase]
        parser.add_argument("--init", default=None, help="checkpoint directory to start from")
        parser.add_argument("--out", required=True, help="checkpoint directory to write")
        parser.add_argument(
            "--run-dir", required=True, help="state.pt, metrics.csv, tensorboard/ of this run"
        )
        parser.add_argument(
            "--steps", type=_positive, default=steps, help=f"optimiser steps (default {steps})"
        )
        parser.add_argument(
            "--batch-size", type=_positive, default=batch, help=f"per replica (default {batch})"
        )
        parser.add_argument("--lr", type=float, default=lr, help=f"peak learning rate (default {lr})")
        _add_phase_knobs(parser, phase)

    everything = cli.add_command(
        "all", "the whole curriculum: vae -> world-model -> planner -> rewarder", _train_all, group="train"
    )
    _add_common(everything)
    everything.add_argument(
        "--out", default=DEFAULT_CHECKPOINT, help=f"final checkpoint (default {DEFAULT_CHECKPOINT})"
    )
    everything.add_argument(
        "--run-root", default=DEFAULT_RUN_ROOT, help=f"phase run dirs (default {DEFAULT_RUN_ROOT})"
    )
    for phase, (steps, batch, _) in defaults.items():
        flag = phase.replace("-", "_")
        everything.add_argument(f"--{phase}-steps", dest=f"{flag}_steps", type=_positive, default=steps)
        everything.add_argument(f"--{phase}-batch-size", dest=f"{flag}_batch", type=_positive, default=batch)
    for phase in PHASES:
        _add_phase_knobs(everything, phase, curriculum=True)
    everything.add_argument(
        "--planner-warmup-steps", type=int, default=50, help="planner LR warm-up (default 50)"
    )
    # The shipped CPU run: futures of all rows, rewarder candidates for the first 1500.
    everything.set_defaults(rewarder_samples=1500)


def _positive(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _crop(text: str) -> tuple[int, int]:
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected HxW such as 32x64, got {text!r}") from error
    return height, width


def _add_common(parser: argparse.ArgumentParser) -> None:
    from model.data.data_spec import add_data_argument

    add_data_argument(parser)
    parser.add_argument(
        "--split", default=None, help="training split (default: train, or navtrain for --data navsim:ROOT)"
    )
    parser.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    parser.add_argument("--cache-dir", default="runs/cache", help="frame/latent caches (default runs/cache)")
    parser.add_argument(
        "--anchors-cache-dir", default="var/cache", help="benchmark anchors (shared with eval)"
    )
    parser.add_argument(
        "--train-samples", type=_positive, default=6000, help="train split rows cached (default 6000)"
    )
    parser.add_argument(
        "--future-samples",
        type=_positive,
        default=None,
        help="rows whose expert/counterfactual futures are VAE-encoded for the world model (default: all)",
    )
    parser.add_argument(
        "--rewarder-samples",
        type=_positive,
        default=None,
        help="rows the rewarder's candidates (PDM + TA-DiT targets) are prepared for (default: all)",
    )
    parser.add_argument("--vocabulary-samples", type=_positive, default=4096)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-resume", dest="resume", action="store_false", help="start over, ignoring state.pt"
    )
    parser.add_argument(
        "--device", choices=("cpu", "cuda"), default=None, help="default: CUDA when available"
    )
    parser.add_argument(
        "--threads", type=_positive, default=None, help="torch threads (default 2 / local replicas)"
    )
    parser.add_argument(
        "--workers", type=_positive, default=2, help="processes for rendering and PDM scoring"
    )
    parser.add_argument("--checkpoint-every", type=_positive, default=100)
    parser.add_argument("--log-every", type=_positive, default=10)
    parser.add_argument("--warmup-steps", type=int, default=0)
    parser.add_argument(
        "--stop-after", type=_positive, default=None, help="save and stop at this step (rerun to continue)"
    )
    parser.add_argument("--no-progress", dest="progress", action="store_false")


def _add_phase_knobs(parser: argparse.ArgumentParser, phase: str, curriculum: bool = False) -> None:
    """A phase's own flags; ``curriculum`` (``train all``) leaves out --reinit, whose phases start fresh
    there anyway."""
    if phase == "vae":
        parser.add_argument("--kl-weight", type=float, default=1e-3)
        parser.add_argument("--crop", type=_crop, default=(32, 64), help="random crop HxW (default 32x64)")
    elif phase == "world-model":
        parser.add_argument("--counterfactual-fraction", type=float, default=0.5)
        parser.add_argument(
            "--trajectory-adaln",
            action="store_true",
            help="add the TA-DiT's adaLN trajectory path (mean trajectory token into the timestep "
            "embedding, zero-initialised) if the init checkpoint lacks it",
        )
        if not curriculum:
            parser.add_argument(
                "--keep-planner",
                action="store_true",
                help="freeze the adapter and leave the planner and rewarder of --init as they are "
                "(they read the adapter), so only the trajectory encoder and TA-DiT learn",
            )
    elif phase == "planner":
        parser.add_argument(
            "--representation", choices=("inherited", "finetune", "scratch"), default="inherited"
        )
        if curriculum:
            return
        parser.add_argument(
            "--reinit",
            dest="reinit_planner",
            action="store_true",
            help="draw fresh planner weights from --seed first (when --init already holds a trained planner)",
        )
    elif phase == "rewarder":
        parser.add_argument(
            "--align-weight", type=float, default=1.0, help="L_align weight (0: trajectory only)"
        )
        parser.add_argument(
            "--candidates-dir",
            default=None,
            help="prepared candidates to reuse (same frozen planner); default RUN_DIR/candidates",
        )
        parser.add_argument(
            "--candidate-sampling",
            choices=("paper", "served"),
            default="paper",
            help="the 7 candidates per row: the paper's top-1 + 3 lowest-PDMS + 3 random of the top-16 "
            "(default), or the served top-5 + the 2 lowest-PDMS of the rest (an ablation)",
        )
        if curriculum:
            return
        parser.add_argument(
            "--reinit",
            dest="reinit_rewarder",
            action="store_true",
            help="draw fresh rewarder weights from --seed first (a second training seed)",
        )


def _options(args: argparse.Namespace, **overrides):
    from model.training.curriculum import PhaseOptions

    fields = PhaseOptions.__dataclass_fields__
    values = {name: getattr(args, name) for name in fields if hasattr(args, name)}
    values["data"] = str(values.get("data", "procedural"))
    values.update(overrides)
    return PhaseOptions(**values)


def _refuse_unscoreable(args: argparse.Namespace) -> bool:
    """nuScenes has raster maps only: the planner's per-anchor PDM targets cannot be computed."""
    if args.data.scoreable:
        return False
    print(
        f"--data {args.data}: training needs the PDM targets of every anchor, hence a vector map; "
        "train on procedural or navsim:ROOT data (nuScenes samples are for `worlddrive eval open-loop`)",
        file=sys.stderr,
    )
    return True


def _train_phase(phase: str):
    def handler(args: argparse.Namespace) -> int:
        from model.training.curriculum import run_phase, set_threads
        from model.training.distributed import is_main_process

        if _refuse_unscoreable(args):
            return 2

        set_threads(args.threads)
        summary = run_phase(phase, _options(args))
        # Under torchrun every rank returns the same summary; one prints it (two would interleave).
        if is_main_process():
            print(json.dumps({"phase": phase, **summary}, default=str))
        return 0

    return handler


def _train_all(args: argparse.Namespace) -> int:
    from model.training.curriculum import CurriculumPlan, run_curriculum, set_threads
    from model.training.distributed import is_main_process

    if _refuse_unscoreable(args):
        return 2
    set_threads(args.threads)
    lr = {phase: schedule.lr for phase, schedule in phase_defaults().items()}
    plan = CurriculumPlan(
        vae=(args.vae_steps, args.vae_batch, lr["vae"]),
        world_model=(args.world_model_steps, args.world_model_batch, lr["world-model"]),
        planner=(args.planner_steps, args.planner_batch, lr["planner"]),
        planner_warmup=args.planner_warmup_steps,
        rewarder=(args.rewarder_steps, args.rewarder_batch, lr["rewarder"]),
    )
    base = _options(args, out=args.out, run_dir=args.run_root)
    results = run_curriculum(base, plan, args.out, args.run_root)
    total = sum(r.get("wall_seconds", 0.0) for r in results.values())
    if is_main_process():
        print(json.dumps({"out": args.out, "total_seconds": total, "phases": results}, default=str))
    return 0

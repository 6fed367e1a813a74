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
from typing import TYPE_CHECKING, Any

from model.evaluation.cli import DEFAULT_CHECKPOINT
from model.presets import PRESET_NAMES
from model.training.schedule import (
    LR_SCHEDULES,
    PHASE_HELP,
    PHASES,
    SHARDINGS,
    describe,
    phase_defaults,
)

if TYPE_CHECKING:
    from worlddrive.cli import CommandLine  # the caller: worlddrive.cli.build_cli

DEFAULT_RUN_ROOT = "runs/curriculum"


def _schedule_help(phase: str) -> str:
    """Every preset's default schedule of ``phase``, for --help."""
    shown = ("cpu", "paper")
    return "; ".join(f"{preset}: {describe(phase_defaults(preset)[phase])}" for preset in shown)


def register(cli: CommandLine) -> None:
    for phase, help_text in PHASE_HELP.items():
        parser = cli.add_command(phase, help_text, _train_phase(phase), group="train")
        _add_common(parser)
        parser.add_argument("--init", default=None, help="checkpoint directory to start from")
        parser.add_argument("--out", required=True, help="checkpoint directory to write")
        parser.add_argument(
            "--run-dir", required=True, help="state.pt, metrics.csv, tensorboard/ of this run"
        )
        schedule = f"(default: the preset's schedule; {_schedule_help(phase)})"
        parser.add_argument("--steps", type=_positive, default=None, help=f"optimiser steps {schedule}")
        parser.add_argument(
            "--epochs", type=float, default=None, help="passes over the rows, in place of --steps"
        )
        parser.add_argument("--batch-size", type=_positive, default=None, help="rows per replica")
        parser.add_argument("--lr", type=float, default=None, help="peak learning rate")
        parser.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=None, help="after the warm-up")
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
    for phase in PHASES:
        flag = phase.replace("-", "_")
        everything.add_argument(
            f"--{phase}-steps",
            dest=f"{flag}_steps",
            type=_positive,
            default=None,
            help=f"default: the preset's ({_schedule_help(phase)})",
        )
        everything.add_argument(f"--{phase}-batch-size", dest=f"{flag}_batch", type=_positive, default=None)
    for phase in PHASES:
        _add_phase_knobs(everything, phase, curriculum=True)
    everything.add_argument(
        "--planner-warmup-steps",
        type=int,
        default=None,
        help="planner LR warm-up (default: cpu 50 steps, paper its schedule's 10 epochs)",
    )
    # The shipped CPU run: futures of all rows, rewarder candidates for the first 1500.
    everything.set_defaults(rewarder_samples=1500)


def _positive(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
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
    parser.add_argument("--preset", choices=PRESET_NAMES, default="cpu")
    parser.add_argument(
        "--cogvideox",
        default=None,
        help="a local CogVideoX-2B directory (diffusers layout): a fresh paper model's VAE and DiT "
        "(without --init; nothing is downloaded)",
    )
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
    parser.add_argument(
        "--warmup-steps", type=int, default=None, help="linear LR warm-up (default: the schedule's)"
    )
    parser.add_argument(
        "--bf16",
        choices=("auto", "on", "off"),
        default="auto",
        help="bf16 autocast (auto: the preset's rule; paper: where bf16 is fast, i.e. CUDA or AMX / "
        "AVX512-BF16 CPUs; cpu: off)",
    )
    parser.add_argument(
        "--activation-checkpointing",
        choices=("auto", "on", "off"),
        default="auto",
        help="recompute the DiT blocks' activations in the backward pass (auto: on for paper presets)",
    )
    parser.add_argument(
        "--sharding",
        choices=("auto", *SHARDINGS),
        default="auto",
        help="the world-model phase under torchrun: fsdp (FSDP2, the DiT sharded) or ddp "
        "(auto: fsdp for paper presets)",
    )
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
            "--representation-steps",
            type=_non_negative,
            default=None,
            help="presets with two world models (paper): fine-tuning steps of the planner-size "
            "representation model after it starts from the trained simulation model (0: the copy "
            "only; default: the world-model phase's steps)",
        )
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


_SWITCH = {"auto": None, "on": True, "off": False}


def _options(args: argparse.Namespace, **overrides):
    """PhaseOptions from the arguments; schedule arguments left at None are filled in later."""
    from model.training.curriculum import PhaseOptions

    fields = PhaseOptions.__dataclass_fields__
    schedule = {"steps", "batch_size", "lr", "lr_schedule", "warmup_steps", "epochs", "warmup_epochs"}
    values = {name: getattr(args, name) for name in fields if hasattr(args, name) and name not in schedule}
    values["data"] = str(values.get("data", "procedural"))
    values["bf16"] = _SWITCH[args.bf16]
    values["activation_checkpointing"] = _SWITCH[args.activation_checkpointing]
    values["sharding"] = None if args.sharding == "auto" else args.sharding
    values.update(overrides)
    return PhaseOptions(**values)


def phase_options(args: argparse.Namespace, phase: str):
    """A single phase's options: the preset's schedule of ``phase`` with the given arguments over it
    (``--steps`` replaces an epoch count, ``--warmup-steps`` a warm-up in epochs)."""
    from dataclasses import replace

    options = _options(args).with_schedule(phase_defaults(args.preset)[phase])
    changes: dict[str, object] = {}
    if args.steps is not None:
        changes.update(steps=args.steps, epochs=None, warmup_epochs=None)
    if args.epochs is not None:
        changes.update(epochs=args.epochs)
    if args.warmup_steps is not None:
        changes.update(warmup_steps=args.warmup_steps, warmup_epochs=None)
    for name in ("batch_size", "lr", "lr_schedule"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    return replace(options, **changes)


def curriculum_plan(args: argparse.Namespace):
    """``train all``'s plan: the preset's schedules with the given per-phase steps and batch sizes."""
    from dataclasses import replace

    from model.training.curriculum import CurriculumPlan

    plan = CurriculumPlan.for_preset(args.preset)
    changes: dict[str, Any] = {}
    for phase in PHASES:
        flag = phase.replace("-", "_")
        schedule = plan.schedule(phase)
        steps, batch = getattr(args, f"{flag}_steps"), getattr(args, f"{flag}_batch")
        if steps is not None:
            schedule = schedule._replace(steps=steps, epochs=None, warmup_epochs=None)
        if batch is not None:
            schedule = schedule._replace(batch_size=batch)
        changes[flag] = schedule
    if args.planner_warmup_steps is not None:
        changes["planner_warmup"] = args.planner_warmup_steps
    return replace(plan, **changes)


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
        summary = run_phase(phase, phase_options(args, phase))
        # Under torchrun every rank returns the same summary; one prints it (two would interleave).
        if is_main_process():
            print(json.dumps({"phase": phase, **summary}, default=str))
        return 0

    return handler


def _train_all(args: argparse.Namespace) -> int:
    from model.training.curriculum import run_curriculum, set_threads
    from model.training.distributed import is_main_process

    if _refuse_unscoreable(args):
        return 2
    set_threads(args.threads)
    plan = curriculum_plan(args)
    base = _options(args, out=args.out, run_dir=args.run_root, warmup_steps=args.warmup_steps or 0)
    results = run_curriculum(base, plan, args.out, args.run_root)
    total = sum(r.get("wall_seconds", 0.0) for r in results.values())
    if is_main_process():
        print(json.dumps({"out": args.out, "total_seconds": total, "phases": results}, default=str))
    return 0

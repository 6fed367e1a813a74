"""``worlddrive train vae|world-model|planner|rewarder|all`` and ``worlddrive eval plan|world-model``.

Every train command runs unchanged under ``torchrun --nproc-per-node N`` (DDP: gloo on CPU, NCCL
on GPU). Heavy imports happen inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys

from model.evaluation.cli import add_scoring_arguments

DEFAULT_CHECKPOINT = "checkpoints/worlddrive-cpu"
DEFAULT_RUN_ROOT = "runs/curriculum"

# (steps, batch per replica, peak LR) per phase: the shipped checkpoint's schedules in one run each
# (README, Training: its VAE ran as 300 + 900 + 1500 steps with warm restarts, its world model as
# 3000 + 1500 + 3000 + 4500, its planner as 4500 + 4500). Also the defaults of
# ``model.training.curriculum.CurriculumPlan``.
PHASE_DEFAULTS = {
    "vae": (2700, 2, 1e-3),
    "world-model": (12000, 16, 1e-3),
    "planner": (9000, 16, 1e-3),
    "rewarder": (1200, 16, 1e-3),
}
PHASE_HELP = {
    "vae": "phase 0 (cpu preset): fit the small causal VAE on procedural frames, then freeze it",
    "world-model": "phase 1: TA-DWM diffusion loss on history latents + expert/counterfactual trajectories",
    "planner": "phase 2: planner with L_plan and PDM targets for all anchors, on inherited frozen encoders",
    "rewarder": "phase 3: Future-aware Rewarder (Bradley-Terry on true PDMS + L_align to the frozen TA-DiT)",
}


def register(cli) -> None:
    for phase, help_text in PHASE_HELP.items():
        parser = cli.add_command(phase, help_text, _train_phase(phase), group="train")
        _add_common(parser)
        steps, batch, lr = PHASE_DEFAULTS[phase]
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
    for phase, (steps, batch, _) in PHASE_DEFAULTS.items():
        flag = phase.replace("-", "_")
        everything.add_argument(f"--{phase}-steps", dest=f"{flag}_steps", type=_positive, default=steps)
        everything.add_argument(f"--{phase}-batch-size", dest=f"{flag}_batch", type=_positive, default=batch)
    for phase in ("vae", "world-model", "planner", "rewarder"):
        _add_phase_knobs(everything, phase, curriculum=True)
    everything.add_argument(
        "--planner-warmup-steps", type=int, default=50, help="planner LR warm-up (default 50)"
    )
    # The shipped CPU run: futures of all rows, rewarder candidates for the first 1500.
    everything.set_defaults(rewarder_samples=1500)

    plan = cli.add_command(
        "plan",
        "PDM-score (NAVSIM v1) or EPDMS-score (NAVSIM v2) a trained checkpoint on a procedural split "
        "beside the baselines",
        _eval_plan,
        group="eval",
    )
    plan.add_argument("--samples", type=_positive, default=300, help="test samples (default 300)")
    add_scoring_arguments(plan)
    plan.add_argument(
        "--top-k",
        type=_positive,
        nargs="+",
        default=None,
        help="rewarder Top-K rows (default: 1 3 5 10 for pdms; the served K for epdms); the served K is "
        "always scored",
    )
    plan.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="NAME=CHECKPOINT",
        help="another checkpoint to score on the same samples (an ablation row); repeatable",
    )
    plan.add_argument("--no-baselines", action="store_true", help="skip the benchmark baselines")
    plan.add_argument("--vocabulary-samples", type=_positive, default=4096)
    plan.add_argument("--anchors-cache-dir", default="var/cache")
    _add_report_arguments(plan)

    world = cli.add_command(
        "world-model",
        "world model vs the renderer's true future: PSNR/SSIM per frame and FID/FVD (not checked against "
        "the reference implementations) for expert and counterfactual trajectories, and the "
        "motion-sensitivity analysis (plot + numbers)",
        _eval_world_model,
        group="eval",
    )
    world.add_argument("--samples", type=_positive, default=32, help="test samples (default 32)")
    world.add_argument("--split", choices=("train", "val", "test"), default="test")
    world.add_argument("--steps", type=_positive, default=None, help="sampling steps (default: the preset's)")
    world.add_argument(
        "--trajectories", type=_positive, default=6, help="trajectories per sample for motion sensitivity"
    )
    world.add_argument("--plot", default="runs/eval/motion_sensitivity.png", help="where the PNG goes")
    world.add_argument(
        "--no-fid-fvd",
        dest="fid_fvd",
        action="store_false",
        help="skip FID / FVD (InceptionV3 + I3D on CPU: about 0.5 s per frame and 2 s per clip on a busy "
        "2-core machine)",
    )
    world.add_argument("--seed", type=int, default=0)
    _add_report_arguments(world)

    heads = cli.add_command(
        "planner-heads",
        "where the planner's top-1 loses PDMS: its pick beside the picks with the true sub-scores of one "
        "head or all five (every anchor PDM-scored), and each head's error",
        _eval_planner_heads,
        group="eval",
    )
    heads.add_argument("--samples", type=_positive, default=300, help="samples of the split (default 300)")
    heads.add_argument("--split", choices=("train", "val", "test"), default="test")
    _add_report_arguments(heads)


def _add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """``--checkpoint``, ``--threads``, ``--json`` and ``--json-out`` of an eval command."""
    parser.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    parser.add_argument("--threads", type=_positive, default=2)
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")
    parser.add_argument("--json-out", default=None, help="also write the JSON report to this file")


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
    values.update(overrides)
    return PhaseOptions(**values)


def _train_phase(phase: str):
    def handler(args: argparse.Namespace) -> int:
        from model.training.curriculum import run_phase, set_threads
        from model.training.distributed import is_main_process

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

    set_threads(args.threads)
    plan = CurriculumPlan(
        vae=(args.vae_steps, args.vae_batch, PHASE_DEFAULTS["vae"][2]),
        world_model=(args.world_model_steps, args.world_model_batch, PHASE_DEFAULTS["world-model"][2]),
        planner=(args.planner_steps, args.planner_batch, PHASE_DEFAULTS["planner"][2]),
        planner_warmup=args.planner_warmup_steps,
        rewarder=(args.rewarder_steps, args.rewarder_batch, PHASE_DEFAULTS["rewarder"][2]),
    )
    base = _options(args, out=args.out, run_dir=args.run_root)
    results = run_curriculum(base, plan, args.out, args.run_root)
    total = sum(r.get("wall_seconds", 0.0) for r in results.values())
    if is_main_process():
        print(json.dumps({"out": args.out, "total_seconds": total, "phases": results}, default=str))
    return 0


def _eval_plan(args: argparse.Namespace) -> int:
    import torch

    from model.data.generate import iter_split
    from model.evaluation.anchors import train_anchors
    from model.evaluation.baselines import baseline_planners
    from model.evaluation.epdms import EPDMS_COLUMNS, epdms_mode, evaluate_baselines_epdms, navsim_version
    from model.evaluation.runner import TABLE_COLUMNS, evaluate
    from model.training.evaluate_plan import (
        evaluate_model,
        evaluate_model_epdms,
        format_reports,
        gap_closed,
        paired_vs_planner,
        table_rows,
    )
    from model.worlddrive import WorldDrive

    try:
        traffic, stages = epdms_mode(args.split, args.metric, args.traffic, args.stages)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 2
    epdms = args.metric == "epdms"
    reactive, two_stage = traffic == "reactive", stages == 2
    torch.set_num_threads(args.threads)
    checkpoints = {"worlddrive": args.checkpoint}
    for entry in args.compare:
        name, sep, path = entry.partition("=")
        if not sep or not name or not path:
            print(f"--compare expects NAME=CHECKPOINT, got {entry!r}", file=sys.stderr)
            return 2
        checkpoints[name] = path
    samples = list(iter_split(args.split, args.samples))
    top_ks = args.top_k or ([] if epdms else [1, 3, 5, 10])
    evaluations = []
    served_k = None
    for name, path in checkpoints.items():
        model = WorldDrive.from_pretrained(path)
        served_k = model.config.topk if served_k is None else served_k
        ks = tuple(sorted({*top_ks, served_k}))
        if epdms:
            evaluation = evaluate_model_epdms(
                model, samples, ks, name, reactive=reactive, two_stage=two_stage
            )
        else:
            evaluation = evaluate_model(model, samples, ks, name=name)
        evaluations.append(evaluation)
    baselines = []
    if not args.no_baselines:
        anchors = train_anchors(args.vocabulary_samples, 256, cache_dir=args.anchors_cache_dir)
        if epdms:
            baselines = evaluate_baselines_epdms(anchors, samples, reactive=reactive, two_stage=two_stage)
        else:
            baselines = evaluate(baseline_planners(anchors), samples)
    reports = [r for e in evaluations for r in e.reports.values()] + baselines
    means = {r.name: r.means()[args.metric] for r in reports}
    main = evaluations[0]
    # what the service runs (k = config.topk); k = 1 is the planner alone
    served = "worlddrive: planner" if served_k == 1 and epdms else f"worlddrive: rewarder top-{served_k}"
    gap = None
    if baselines and served in means:
        gap = gap_closed(means[served], means["constant_velocity"], means["expert"])
    out = {
        "split": args.split,
        "metric": args.metric,
        "navsim_version": navsim_version(args.metric),
        "traffic": traffic,
        "stages": stages,
        "samples": len(samples),
        "checkpoints": checkpoints,
        "rows": table_rows(reports),
        "served_row": served,
        "gap_closed_vs_constant_velocity": gap,
        "paired_vs_planner": {e.name: paired_vs_planner(e, args.metric) for e in evaluations},
        "seconds": {e.name: {"plan": e.plan_seconds, "score": e.score_seconds} for e in evaluations},
    }
    _write_json(out, args.json_out)
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    if epdms:
        print(
            f"Procedural benchmark, {args.split} split, {len(samples)} samples, NAVSIM v2 EPDMS "
            f"({traffic} traffic, {stages}-stage; sub-scores, EPDMS and v1 PDMS in %)"
        )
    else:
        print(f"Procedural benchmark, {args.split} split, {len(samples)} samples (sub-scores and PDMS in %)")
    print(format_reports(reports, EPDMS_COLUMNS if epdms else TABLE_COLUMNS))
    if gap is not None:
        print(
            f"\n{served} closes {100 * gap:.1f}% of the constant-velocity -> expert {args.metric.upper()} gap"
        )
    print(f"\nPaired {args.metric.upper()} difference from the same model's planner alone, same samples:")
    paired = out["paired_vs_planner"]
    width = max((len(f"{n}: {v}") for n, variants in paired.items() for v in variants), default=0) + 2
    for name, variants in paired.items():
        for variant, d in variants.items():
            print(
                f"  {f'{name}: {variant}':<{width}}{100 * d['mean']:+6.2f} "
                f"+- {100 * d['standard_error']:.2f} "
                f"(better in {100 * d['better']:.0f} %, worse in {100 * d['worse']:.0f} %)"
            )
    print(f"plan {main.plan_seconds:.1f} s, score {main.score_seconds:.1f} s ({args.checkpoint})")
    return 0


def _eval_world_model(args: argparse.Namespace) -> int:
    import torch

    from model.training.evaluate_world_model import evaluate_world_model, format_report
    from model.worlddrive import WorldDrive

    torch.set_num_threads(args.threads)
    model = WorldDrive.from_pretrained(args.checkpoint)
    report = evaluate_world_model(
        model,
        args.split,
        args.samples,
        steps=args.steps,
        trajectories=args.trajectories,
        seed=args.seed,
        plot_path=args.plot,
        fid_fvd=args.fid_fvd,
    )
    _write_json(report, args.json_out)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(format_report(report))
    return 0


def _eval_planner_heads(args: argparse.Namespace) -> int:
    import torch

    from model.data.generate import iter_split
    from model.training.diagnose_planner import collect_head_inputs, diagnose_heads, format_diagnosis
    from model.worlddrive import WorldDrive

    torch.set_num_threads(args.threads)
    model = WorldDrive.from_pretrained(args.checkpoint)
    samples = list(iter_split(args.split, args.samples))
    report = diagnose_heads(collect_head_inputs(model, samples))
    report.update(split=args.split, checkpoint=args.checkpoint)
    _write_json(report, args.json_out)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    title = f"Planner heads, {args.split} split, {report['samples']} samples ({args.checkpoint}; PDMS in %)"
    print(format_diagnosis(report, title))
    return 0


def _write_json(report: dict, path: str | None) -> None:
    if path is None:
        return
    from pathlib import Path

    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(report, indent=2))

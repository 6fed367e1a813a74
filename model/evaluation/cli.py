"""``worlddrive eval baselines|plan|world-model|planner-heads`` and ``worlddrive bench data``.

- ``eval baselines``: the baseline planners' table (PDMS or EPDMS) on a procedural benchmark split;
- ``eval plan``: a trained checkpoint's planner and rewarder rows beside them (``model.evaluation.plan``);
- ``eval world-model``: the world model against the renderer's true futures
  (``model.evaluation.world_model``);
- ``eval planner-heads``: where the planner's top-1 loses PDMS, head by head
  (``model.evaluation.planner_heads``);
- ``eval closed-loop``: planners driving procedural routes (``model.evaluation.closed_loop``);
- ``bench data``: the benchmark's own cost (generating, rendering, scoring).

Heavy imports (torch, the model, the benchmark) happen inside the handlers, so building the command
line (``worlddrive --help``) stays cheap.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Sequence

    from model.evaluation.runner import PlannerReport
    from worlddrive.cli import CommandLine  # the caller: worlddrive.cli.build_cli

# The shipped checkpoint (what ``worlddrive train all`` writes by default).
DEFAULT_CHECKPOINT = "checkpoints/worlddrive-cpu"


def register(cli: CommandLine) -> None:
    parser = cli.add_command(
        "baselines",
        "PDM-score (NAVSIM v1) or EPDMS-score (NAVSIM v2) the baseline planners (expert, constant "
        "velocity, stand still, random anchor, vocabulary oracle) on a procedural split",
        _baselines,
        group="eval",
    )
    parser.add_argument(
        "--samples", type=_positive, default=None, help="samples to score (default 500; a real split: all)"
    )
    add_scoring_arguments(parser)
    parser.add_argument(
        "--vocabulary-samples",
        type=_positive,
        default=4096,
        help="train samples whose expert trajectories the 256-anchor k-means is fitted on (default 4096)",
    )
    parser.add_argument(
        "--num-anchors", type=_positive, default=256, help="k-means vocabulary size (default 256)"
    )
    parser.add_argument("--cache-dir", default="var/cache", help="where fitted anchors are cached")
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")

    plan = cli.add_command(
        "plan",
        "PDM-score (NAVSIM v1) or EPDMS-score (NAVSIM v2) a trained checkpoint on a procedural split "
        "beside the baselines",
        _eval_plan,
        group="eval",
    )
    plan.add_argument(
        "--samples", type=_positive, default=None, help="test samples (default 300; a real split: all)"
    )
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

    open_loop = cli.add_command(
        "open-loop",
        "nuScenes-style open-loop L2 (1/2/3 s) and collision rate of a checkpoint's plan and the baselines "
        "(SparseDrive protocol, ST-P3/VAD averaging) on nuScenes, NAVSIM or procedural samples",
        _eval_open_loop,
        group="eval",
    )
    from model.data.data_spec import add_data_argument

    add_data_argument(open_loop)
    open_loop.add_argument("--split", default=None, help="default: val (nuscenes), navtest, test")
    open_loop.add_argument(
        "--samples", type=_positive, default=None, help="samples (default 300; a real split: all)"
    )
    _add_report_arguments(open_loop)

    world = cli.add_command(
        "world-model",
        "world model vs the renderer's true future: PSNR/SSIM per frame and FID/FVD (not checked against "
        "the reference implementations) for expert and counterfactual trajectories, and the "
        "motion-sensitivity analysis (plot + numbers)",
        _eval_world_model,
        group="eval",
    )
    add_data_argument(world)
    world.add_argument("--samples", type=_positive, default=32, help="test samples (default 32)")
    world.add_argument("--split", default=None, help="default: test, navtest (navsim), val (nuscenes)")
    world.add_argument("--steps", type=_positive, default=None, help="sampling steps (default: the preset's)")
    world.add_argument(
        "--trajectories", type=_positive, default=6, help="trajectories per sample for motion sensitivity"
    )
    world.add_argument("--plot", default="runs/eval/motion_sensitivity.png", help="where the PNG goes")
    world.add_argument(
        "--no-fid-fvd",
        dest="fid_fvd",
        action="store_false",
        help="skip FID / FVD (InceptionV3 features of every frame and I3D features of every clip: the "
        "slowest part of the report on a CPU)",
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

    closed = cli.add_command(
        "closed-loop",
        "drive procedural routes in closed loop (bicycle model + tracker, reactive traffic, signals, the "
        "camera re-rendered each tick): WorldDrive and the baselines, a CLS-style driving score, an MP4",
        _eval_closed_loop,
        group="eval",
    )
    from model.evaluation.closed_loop.command import add_arguments as add_closed_loop_arguments

    add_closed_loop_arguments(closed)

    bench = cli.add_command(
        "data",
        "time the procedural benchmark: generating samples, rendering their 13 frames, PDM-scoring anchors",
        _bench_data,
        group="bench",
    )
    bench.add_argument("--samples", type=_positive, default=200, help="samples to time (default 200)")
    bench.add_argument("--split", choices=("train", "val", "test"), default="train")
    bench.add_argument("--height", type=_positive, default=64)
    bench.add_argument("--width", type=_positive, default=128)
    bench.add_argument("--num-anchors", type=_positive, default=256, help="trajectories scored per sample")
    bench.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")


def _positive(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """``--checkpoint``, ``--threads``, ``--json`` and ``--json-out`` of an eval command."""
    parser.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    parser.add_argument("--threads", type=_positive, default=2)
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")
    parser.add_argument("--json-out", default=None, help="also write the JSON report to this file")


def _scored_samples(args: argparse.Namespace, procedural_count: int) -> list:
    """The samples ``--data`` / ``--split`` / ``--samples`` name (``model.data.sources``); sets
    ``args.split`` to the source's default test split when not given. Raises ValueError."""
    from model.data.sources import DEFAULT_TEST_SPLIT, load_samples

    args.split = args.split or DEFAULT_TEST_SPLIT[args.data.kind]
    if not args.data.scoreable:
        raise ValueError(
            f"{args.data.kind} samples have no map: PDM scoring needs --data procedural or navsim"
        )
    count = args.samples or (procedural_count if args.data.kind == "procedural" else None)
    samples = load_samples(args.data, args.split, count)
    if not samples:
        raise ValueError(f"{args.data} {args.split}: no samples")
    return samples


def _title(args: argparse.Namespace, count: int) -> str:
    from model.data.sources import describe

    return f"{describe(args.data, args.split)}, {count} samples"


def _baselines(args: argparse.Namespace) -> int:
    from model.data.openscene import DataLayoutError
    from model.evaluation.anchors import train_anchors
    from model.evaluation.baselines import baseline_planners
    from model.evaluation.epdms import epdms_mode, navsim_version
    from model.evaluation.runner import evaluate, format_table

    try:
        traffic, stages = epdms_mode(args.split or "test", args.metric, args.traffic, args.stages)
        t0 = time.perf_counter()
        samples = _scored_samples(args, 500)
        generate_s = time.perf_counter() - t0
    except (ValueError, DataLayoutError) as error:
        print(error, file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    if args.vocabulary_samples < args.num_anchors:
        print(f"--vocabulary-samples must be at least --num-anchors ({args.num_anchors})", file=sys.stderr)
        return 2
    anchors = train_anchors(args.vocabulary_samples, args.num_anchors, cache_dir=args.cache_dir)
    vocabulary_s = time.perf_counter() - t0
    columns = None
    reports: Sequence[PlannerReport]
    if args.metric == "epdms":
        from model.evaluation.epdms import EPDMS_COLUMNS, evaluate_baselines_epdms

        reports = evaluate_baselines_epdms(
            anchors, samples, reactive=traffic == "reactive", two_stage=stages == 2
        )
        columns = EPDMS_COLUMNS
    else:
        reports = evaluate(baseline_planners(anchors), samples)
    if args.json:
        out = {
            "data": str(args.data),
            "split": args.split,
            "metric": args.metric,
            "navsim_version": navsim_version(args.metric),
            "traffic": traffic,
            "stages": stages,
            "samples": len(samples),
            "vocabulary_samples": args.vocabulary_samples,
            "num_anchors": len(anchors),
            "seconds": {"vocabulary": vocabulary_s, "generate": generate_s},
            "planners": {
                r.name: {
                    "metrics": r.means(),
                    "plan_seconds": r.plan_seconds,
                    "score_seconds": r.score_seconds,
                }
                for r in reports
            },
        }
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    if columns is None:
        print(f"{_title(args, len(samples))} (sub-scores and PDMS in %)")
        print(format_table(reports))
    else:
        print(
            f"{_title(args, len(samples))}, NAVSIM v2 EPDMS "
            f"({traffic} traffic, {stages}-stage; sub-scores, EPDMS and v1 PDMS in %)"
        )
        print(format_table(reports, columns))
    print()
    print(
        f"{len(anchors)} anchors (k-means on {args.vocabulary_samples} train experts): {vocabulary_s:.1f} s"
    )
    print(f"generate {len(samples)} {args.split} samples: {generate_s:.1f} s")
    for r in reports:
        print(f"{r.name:<20} plan {r.plan_seconds:7.2f} s   score {r.score_seconds:7.2f} s")
    return 0


def _arc_plans(count: int):
    """(count, 8, 3) constant-speed, constant-curvature plans (0-15 m/s, |kappa| <= 0.05 / m)."""
    import numpy as np

    rng = np.random.default_rng(0)
    arc = rng.uniform(0.0, 15.0, (count, 1)) * 0.5 * np.arange(1, 9)
    kappa = rng.choice([-1.0, 1.0], (count, 1)) * rng.uniform(1e-4, 0.05, (count, 1))
    heading = kappa * arc
    return np.stack([np.sin(heading) / kappa, (1.0 - np.cos(heading)) / kappa, heading], -1)


def _bench_data(args: argparse.Namespace) -> int:
    import numpy as np

    from model.data.generate import make_sample
    from model.evaluation.pdm import PDMScorer

    plans = _arc_plans(args.num_anchors)
    scorer = PDMScorer()
    timings: dict[str, list[float]] = {
        "generate": [],
        "render_13_frames": [],
        "score_one": [],
        "score_batch": [],
    }
    for index in range(args.samples):
        t0 = time.perf_counter()
        sample = make_sample(args.split, index)
        t1 = time.perf_counter()
        sample.history_frames(args.height, args.width)
        sample.future_frames(args.height, args.width)
        t2 = time.perf_counter()
        context = sample.scorer_context()
        scorer.score(sample.expert_trajectory, context)
        t3 = time.perf_counter()
        scorer.score(plans, context)
        t4 = time.perf_counter()
        for key, value in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            timings[key].append(value)
    summary = {
        key: {
            "mean_ms": 1e3 * float(np.mean(v)),
            "p90_ms": 1e3 * float(np.percentile(v, 90)),
            "total_s": float(np.sum(v)),
        }
        for key, v in timings.items()
    }
    if args.json:
        json.dump(
            {
                "samples": args.samples,
                "split": args.split,
                "size": [args.height, args.width],
                "num_anchors": args.num_anchors,
                "timings": summary,
            },
            sys.stdout,
            indent=2,
        )
        sys.stdout.write("\n")
        return 0
    print(
        f"Procedural benchmark timing: {args.samples} {args.split} samples, frames "
        f"{args.height}x{args.width}, {args.num_anchors} trajectories scored per sample (one process)"
    )
    print(f"{'stage':<18}{'mean ms':>10}{'p90 ms':>10}{'total s':>10}")
    labels = {"score_batch": f"score_{args.num_anchors}"}
    for key, row in summary.items():
        print(
            f"{labels.get(key, key):<18}{row['mean_ms']:>10.1f}{row['p90_ms']:>10.1f}{row['total_s']:>10.1f}"
        )
    return 0


def add_scoring_arguments(parser: argparse.ArgumentParser) -> None:
    """``--split``, ``--metric``, ``--traffic`` and ``--stages``: how a planner is scored (shared by
    ``eval baselines`` and ``eval plan``; resolve them with :func:`model.evaluation.epdms.epdms_mode`)."""
    from model.data.data_spec import add_data_argument

    add_data_argument(parser)
    parser.add_argument(
        "--split",
        default=None,
        help="procedural: train, val, test or hard (signalised intersections, reactive traffic, two-stage "
        "follow-ups); navsim: navtest, navtrain, navmini or a navsim_logs directory (default test / navtest)",
    )
    parser.add_argument(
        "--metric",
        choices=("pdms", "epdms"),
        default="pdms",
        help="pdms: NAVSIM v1 table; epdms: NAVSIM v2 sub-scores and EPDMS, PDMS beside (default pdms)",
    )
    parser.add_argument(
        "--traffic",
        choices=("log", "reactive"),
        default=None,
        help="background traffic for EPDMS: log replay or reactive IDM (default: reactive on hard, else log)",
    )
    parser.add_argument(
        "--stages",
        type=int,
        choices=(1, 2),
        default=None,
        help="EPDMS pseudo-simulation stages (default: 2 on hard, else 1)",
    )


def _eval_plan(args: argparse.Namespace) -> int:
    import torch

    from model.data.openscene import DataLayoutError
    from model.evaluation.anchors import train_anchors
    from model.evaluation.baselines import baseline_planners
    from model.evaluation.epdms import EPDMS_COLUMNS, epdms_mode, evaluate_baselines_epdms, navsim_version
    from model.evaluation.plan import (
        evaluate_model,
        evaluate_model_epdms,
        format_reports,
        gap_closed,
        paired_vs_planner,
        table_rows,
    )
    from model.evaluation.runner import TABLE_COLUMNS, evaluate
    from model.worlddrive import WorldDrive

    try:
        traffic, stages = epdms_mode(args.split or "test", args.metric, args.traffic, args.stages)
        samples = _scored_samples(args, 300)
    except (ValueError, DataLayoutError) as error:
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
    top_ks = args.top_k or ([] if epdms else [1, 3, 5, 10])
    evaluations = []
    served_k = None
    model_anchors = None
    for name, path in checkpoints.items():
        model = WorldDrive.from_pretrained(path)
        if served_k is None:  # the first (main) checkpoint
            served_k = model.config.topk
            model_anchors = model.vocabulary.anchors.astype("float64")
        ks = tuple(sorted({*top_ks, served_k}))
        if epdms:
            evaluation = evaluate_model_epdms(
                model, samples, ks, name, reactive=reactive, two_stage=two_stage
            )
        else:
            evaluation = evaluate_model(model, samples, ks, name=name)
        evaluations.append(evaluation)
    baselines: Sequence[PlannerReport] = []
    if not args.no_baselines:
        if args.data.kind == "procedural":
            anchors = train_anchors(args.vocabulary_samples, 256, cache_dir=args.anchors_cache_dir)
        else:  # real data: the vocabulary the checkpoint was trained with (k-means of its train split)
            assert model_anchors is not None
            anchors = model_anchors
        if epdms:
            baselines = evaluate_baselines_epdms(anchors, samples, reactive=reactive, two_stage=two_stage)
        else:
            baselines = evaluate(baseline_planners(anchors), samples)
    reports: list[PlannerReport] = [r for e in evaluations for r in e.reports.values()]
    reports += baselines
    means = {r.name: r.means()[args.metric] for r in reports}
    main = evaluations[0]
    # what the service runs (k = config.topk); k = 1 is the planner alone
    served = "worlddrive: planner" if served_k == 1 and epdms else f"worlddrive: rewarder top-{served_k}"
    gap = None
    if baselines and served in means:
        gap = gap_closed(means[served], means["constant_velocity"], means["expert"])
    out = {
        "data": str(args.data),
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
            f"{_title(args, len(samples))}, NAVSIM v2 EPDMS "
            f"({traffic} traffic, {stages}-stage; sub-scores, EPDMS and v1 PDMS in %)"
        )
    else:
        print(f"{_title(args, len(samples))} (sub-scores and PDMS in %)")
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


def _eval_open_loop(args: argparse.Namespace) -> int:
    import torch

    from model.data.openscene import DataLayoutError
    from model.data.sources import DEFAULT_TEST_SPLIT, describe, load_samples
    from model.evaluation.open_loop import baseline_functions, evaluate_open_loop, format_open_loop
    from model.evaluation.plan import plan_function
    from model.worlddrive import WorldDrive

    args.split = args.split or DEFAULT_TEST_SPLIT[args.data.kind]
    try:
        count = args.samples or (300 if args.data.kind == "procedural" else None)
        samples = load_samples(args.data, args.split, count)
    except (ValueError, DataLayoutError) as error:
        print(error, file=sys.stderr)
        return 2
    if not samples:
        print(f"{args.data} {args.split}: no samples", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    model = WorldDrive.from_pretrained(args.checkpoint)
    model.eval()
    planners = {
        "worlddrive: planner": _ignore_samples(plan_function(model, 1)),
        f"worlddrive: rewarder top-{model.config.topk}": _ignore_samples(
            plan_function(model, model.config.topk)
        ),
        **baseline_functions(),
    }
    results = evaluate_open_loop(planners, samples)
    out = {
        "data": str(args.data),
        "split": args.split,
        "samples": len(samples),
        "checkpoint": args.checkpoint,
        "protocol": "SparseDrive planning_eval, ST-P3/VAD averaging",
        "planners": results,
    }
    _write_json(out, args.json_out)
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(format_open_loop(results, f"{describe(args.data, args.split)}, {len(samples)} samples, open loop"))
    return 0


def _ignore_samples(plan):
    return lambda inputs, samples: plan(inputs)


def _eval_world_model(args: argparse.Namespace) -> int:
    import torch

    from model.data.data_spec import DEFAULT_TEST_SPLIT
    from model.data.openscene import DataLayoutError
    from model.evaluation.world_model import evaluate_world_model, format_report
    from model.worlddrive import WorldDrive

    torch.set_num_threads(args.threads)
    args.split = args.split or DEFAULT_TEST_SPLIT[args.data.kind]
    try:
        args.data.check_split(args.split)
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
            data=args.data,
        )
    except (ValueError, DataLayoutError) as error:
        print(error, file=sys.stderr)
        return 2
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
    from model.evaluation.planner_heads import collect_head_inputs, diagnose_heads, format_diagnosis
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


def _eval_closed_loop(args: argparse.Namespace) -> int:
    from model.evaluation.closed_loop.command import main

    return main(args)


def _write_json(report: dict[str, Any], path: str | None) -> None:
    if path is None:
        return
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(report, indent=2))

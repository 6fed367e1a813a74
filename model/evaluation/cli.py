"""``worlddrive eval baselines``: the baseline table (PDMS or EPDMS) on a procedural benchmark split."""

from __future__ import annotations

import argparse
import json
import sys
import time


def register(cli) -> None:
    parser = cli.add_command(
        "baselines",
        "PDM-score (NAVSIM v1) or EPDMS-score (NAVSIM v2) the baseline planners (expert, constant "
        "velocity, stand still, random anchor, vocabulary oracle) on a procedural split",
        _baselines,
        group="eval",
    )
    parser.add_argument("--samples", type=_positive, default=500, help="samples to score (default 500)")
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


def _baselines(args: argparse.Namespace) -> int:
    from model.data.generate import iter_split
    from model.evaluation.anchors import train_anchors
    from model.evaluation.baselines import baseline_planners
    from model.evaluation.epdms import epdms_mode, navsim_version
    from model.evaluation.runner import evaluate, format_table

    try:
        traffic, stages = epdms_mode(args.split, args.metric, args.traffic, args.stages)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    if args.vocabulary_samples < args.num_anchors:
        print(f"--vocabulary-samples must be at least --num-anchors ({args.num_anchors})", file=sys.stderr)
        return 2
    anchors = train_anchors(args.vocabulary_samples, args.num_anchors, cache_dir=args.cache_dir)
    vocabulary_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    samples = list(iter_split(args.split, args.samples))
    generate_s = time.perf_counter() - t0
    columns = None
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
        print(f"Procedural benchmark, {args.split} split, {len(samples)} samples (sub-scores and PDMS in %)")
        print(format_table(reports))
    else:
        print(
            f"Procedural benchmark, {args.split} split, {len(samples)} samples, NAVSIM v2 EPDMS "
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
    timings = {"generate": [], "render_13_frames": [], "score_one": [], "score_batch": []}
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
    parser.add_argument(
        "--split",
        choices=("train", "val", "test", "hard"),
        default="test",
        help="hard: signalised intersections, reactive traffic, two-stage follow-ups (default test)",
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

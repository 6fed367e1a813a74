"""``worlddrive eval baselines``: the baseline table on the procedural benchmark's test split."""

from __future__ import annotations

import argparse
import json
import sys
import time


def register(cli) -> None:
    parser = cli.add_command(
        "baselines",
        "PDM-score the baseline planners (expert, constant velocity, stand still, random anchor, "
        "vocabulary oracle) on the procedural test split",
        _baselines,
        group="eval",
    )
    parser.add_argument("--samples", type=_positive, default=500, help="test samples to score (default 500)")
    parser.add_argument("--split", choices=("train", "val", "test"), default="test")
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


def _positive(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _baselines(args: argparse.Namespace) -> int:
    from model.data.generate import iter_split
    from model.evaluation.anchors import train_anchors
    from model.evaluation.baselines import baseline_planners
    from model.evaluation.runner import evaluate, format_table

    t0 = time.perf_counter()
    if args.vocabulary_samples < args.num_anchors:
        print(f"--vocabulary-samples must be at least --num-anchors ({args.num_anchors})", file=sys.stderr)
        return 2
    anchors = train_anchors(args.vocabulary_samples, args.num_anchors, cache_dir=args.cache_dir)
    vocabulary_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    samples = list(iter_split(args.split, args.samples))
    generate_s = time.perf_counter() - t0
    reports = evaluate(baseline_planners(anchors), samples)
    if args.json:
        out = {
            "split": args.split,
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
    print(f"Procedural benchmark, {args.split} split, {len(samples)} samples (sub-scores and PDMS in %)")
    print(format_table(reports))
    print()
    print(
        f"{len(anchors)} anchors (k-means on {args.vocabulary_samples} train experts): {vocabulary_s:.1f} s"
    )
    print(f"generate {len(samples)} {args.split} samples: {generate_s:.1f} s")
    for r in reports:
        print(f"{r.name:<20} plan {r.plan_seconds:7.2f} s   score {r.score_seconds:7.2f} s")
    return 0

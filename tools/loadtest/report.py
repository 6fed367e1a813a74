"""Tables, the JSON report and the latency-vs-offered-load plot of a load test, from the levels'
``LevelResult.summary()`` dicts (``worlddrive loadtest``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

PERCENTILE_KEYS: tuple[str, ...] = ("p50", "p90", "p99", "p99.9", "max")


def _cell(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}" if abs(value) >= 10 else f"{value:.2f}"
    return str(value)


def format_table(levels: list[dict[str, Any]]) -> str:
    """A Markdown table: one row per level and endpoint (2xx latency from intended send time, ms)."""
    header = (
        "| endpoint | offered rps | achieved 2xx rps | sent | 2xx | 4xx | 503 | 5xx | timeout | "
        + " | ".join(f"{key} ms" for key in PERCENTILE_KEYS)
        + " |"
    )
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for level in levels:
        for endpoint in ("plan", "simulate"):
            stats = level[endpoint]
            if not stats["sent"]:
                continue
            outcomes = stats["outcomes"]
            cells = [
                f"/{endpoint}",
                _cell(stats["offered_rps"]),
                _cell(stats["achieved_ok_rps"]),
                str(stats["sent"]),
                *(str(outcomes[name]) for name in ("2xx", "4xx", "503", "5xx")),
                str(outcomes["timeout"] + outcomes["connection_error"]),
                *(_cell(stats["ok_latency_ms"][key]) for key in PERCENTILE_KEYS),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_jobs_table(levels: list[dict[str, Any]]) -> str:
    """A Markdown table of simulation jobs per level: terminal states and completion times (s)."""
    lines = [
        "| /plan offered rps | /simulate offered rps | jobs succeeded | other outcomes | "
        "completion p50 s | p90 s | max s | server queue wait p50 s | server run p50 s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for level in levels:
        simulate = level["simulate"]
        if not simulate["sent"]:
            continue
        jobs = simulate["jobs"]
        outcomes = dict(jobs["outcomes"])
        succeeded = outcomes.pop("succeeded", 0)
        other = ", ".join(f"{name} {count}" for name, count in outcomes.items()) or "-"
        completion = jobs["completion_s"]
        cells = [
            _cell(level["plan"]["offered_rps"]),
            _cell(simulate["offered_rps"]),
            str(succeeded),
            other,
            _cell(completion["p50"]),
            _cell(completion["p90"]),
            _cell(completion["max"]),
            _cell(jobs["server_queue_wait_s"]["p50"]),
            _cell(jobs["server_run_s"]["p50"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_json(report: dict[str, Any], path: Path) -> None:
    """Write ``report`` as indented JSON, creating the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")


def plot_sweep(levels: list[dict[str, Any]], path: Path, title: str = "WorldDrive load test") -> None:
    """PNG: /plan 2xx latency percentiles vs offered /plan rate (log y), and the 2xx fraction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    offered = [level["plan"]["offered_rps"] for level in levels]
    figure, (latency_axis, success_axis) = plt.subplots(
        2, 1, figsize=(7, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]}
    )
    for key, style in zip(PERCENTILE_KEYS, ("o-", "s-", "^-", "v-", "x--"), strict=True):
        values = [level["plan"]["ok_latency_ms"][key] for level in levels]
        points = [(x, y) for x, y in zip(offered, values, strict=True) if y is not None]
        if points:
            latency_axis.plot(*zip(*points, strict=True), style, label=key)
    latency_axis.set_yscale("log")
    latency_axis.set_ylabel("/plan 2xx latency from intended send (ms)")
    latency_axis.grid(True, which="both", alpha=0.3)
    latency_axis.legend(ncol=5, fontsize=8)
    simulate_rates = sorted({level["simulate"]["nominal_rps"] for level in levels})
    arrivals = sorted({level["arrivals"] for level in levels})
    latency_axis.set_title(
        f"{title}: {', '.join(arrivals)} arrivals, "
        f"/simulate at {', '.join(f'{r:g}' for r in simulate_rates)} rps"
    )
    success = [100 * (level["plan"]["ok_fraction"] or 0.0) for level in levels]
    achieved = [level["plan"]["achieved_ok_rps"] for level in levels]
    success_axis.plot(offered, success, "o-", color="tab:green", label="2xx %")
    success_axis.set_ylabel("2xx %")
    success_axis.set_ylim(-5, 105)
    success_axis.set_xlabel("offered /plan rate (requests/s)")
    success_axis.grid(True, alpha=0.3)
    rate_axis = success_axis.twinx()
    rate_axis.plot(offered, achieved, "d:", color="tab:purple", label="achieved 2xx rps")
    rate_axis.plot(offered, offered, "-", color="0.7", linewidth=0.8, label="offered")
    rate_axis.set_ylabel("rps")
    handles = success_axis.get_legend_handles_labels()[0] + rate_axis.get_legend_handles_labels()[0]
    success_axis.legend(handles, [h.get_label() for h in handles], fontsize=8, loc="lower left")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)

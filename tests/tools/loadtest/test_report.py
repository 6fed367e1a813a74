"""Report tables and plot from level summaries."""

from __future__ import annotations

from tools.loadtest.histogram import LatencyHistogram
from tools.loadtest.loadgen import EndpointStats, JobStats, LevelResult, LoadSpec, Sample
from tools.loadtest.report import format_jobs_table, format_table, plot_sweep


def level(plan_rate: float, ok: int, shed: int) -> dict:
    spec = LoadSpec(plan_rate=plan_rate, simulate_rate=0.5, duration_s=10.0)
    plan, simulate, jobs = EndpointStats(plan_rate), EndpointStats(0.5), JobStats()
    for index in range(ok + shed):  # answered 1 s into the level
        plan.record(Sample(1.0 - (0.05 + 0.001 * index), 1.0, 200 if index < ok else 503))
    for _ in range(2):
        simulate.record(Sample(1.0 - 0.01, 1.0, 202))
        jobs.outcomes["succeeded"] += 1
        jobs.completion.record(3.0)
    jobs.outcomes["failed"] += 1
    return LevelResult(spec, plan, simulate, jobs, LatencyHistogram(), 12.0).summary()


def test_tables_have_one_row_per_endpoint_and_level() -> None:
    levels = [level(2.0, 20, 0), level(8.0, 60, 20)]
    table = format_table(levels).splitlines()
    assert table[0].startswith("| endpoint | offered rps | achieved 2xx rps |") and "p99.9 ms" in table[0]
    assert len(table) == 2 + 4
    assert table[4].startswith("| /plan | 8.00 | 6.00 | 80 | 60 | 0 | 20 | 0 | 0 |")
    jobs = format_jobs_table(levels).splitlines()
    assert len(jobs) == 2 + 2 and "| 2 | failed 1 | 3.00 |" in jobs[2]


def test_sweep_plot_is_a_png(tmp_path) -> None:
    path = tmp_path / "plot.png"
    plot_sweep([level(2.0, 20, 0), level(8.0, 60, 20)], path)
    assert path.read_bytes().startswith(b"\x89PNG")

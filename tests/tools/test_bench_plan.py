"""``worlddrive bench plan``'s parts: the capacity search, and every step against a real server."""

from __future__ import annotations

import json
import math

import pytest
from live_server import live_server
from service_testkit import make_client

from tools.bench.plan import (
    BenchOptions,
    CapacitySearch,
    bench_targets,
    bucket_fractions,
    make_target,
    parse_variant,
    server_rejections,
)
from tools.loadtest.arrivals import arrival_count
from tools.loadtest.loadgen import EndpointStats, LevelResult, LoadSpec, Sample


def level(rate: float, latencies_ms: list[float], status: int = 200) -> LevelResult:
    samples = [Sample(i / rate, i / rate + ms / 1000, status) for i, ms in enumerate(latencies_ms)]
    return LevelResult(LoadSpec(rate, 0.0, len(latencies_ms) / rate), EndpointStats(rate, samples))


def test_capacity_search_ramps_to_the_first_miss_then_bisects():
    # A server whose p99 stays at 30 ms up to 20 req/s and is 80 ms beyond.
    options = BenchOptions(search_steps=20, confirm_misses=False)
    search = CapacitySearch(8.0, options)
    offered = []
    while search.rate is not None:
        rate = search.rate
        offered.append(rate)
        search.record(level(rate, [30.0 if rate <= 20.0 else 80.0] * 200))
    assert offered[:4] == pytest.approx([8.0, 8.0 * 1.35, 8.0 * 1.35**2, 8.0 * 1.35**3])  # 8 .. 19.7
    assert 20.0 / 1.08 <= search.capacity <= 20.0  # bisected to within 8 % of the true limit
    assert search.failed is not None and search.failed / search.capacity < 1.08


def test_a_missed_level_is_confirmed_before_the_ramp_ends():
    search = CapacitySearch(10.0, BenchOptions())
    search.record(level(10.0, [30.0] * 200))
    assert search.rate == 10.0 * 1.35
    assert search.record(level(13.5, [80.0] * 200))["meets_slo"] is False  # one stall...
    assert search.rate == 13.5 and search.failed is None  # ...is run again at the same rate
    assert search.record(level(13.5, [30.0] * 200))["confirming"] is True
    assert search.passed == 13.5 and search.rate == 13.5 * 1.35  # it passed: the ramp goes on
    search.record(level(search.rate, [80.0] * 200))
    search.record(level(search.rate, [80.0] * 200))  # missed twice: the rate fails
    assert search.failed == 13.5 * 1.35 and search.rate == math.sqrt(13.5 * 13.5 * 1.35)


def test_a_level_with_a_refusal_beyond_the_percentile_fails_the_search():
    search = CapacitySearch(10.0, BenchOptions(confirm_misses=False))
    answers = level(10.0, [20.0] * 196)
    answers.plan.samples += level(10.0, [1.0] * 4, status=503).plan.samples  # 2 % refused: p99 is a miss
    assert search.record(answers)["meets_slo"] is False
    assert search.capacity == 0.0 and search.rate == 10.0 / 1.6


def test_server_timings_are_read_from_the_bucket_difference():
    before = {0.001: 2.0, 0.005: 3.0, float("inf"): 4.0}
    after = {0.001: 10.0, 0.005: 12.0, float("inf"): 14.0}
    assert server_rejections(before, after) == {"count": 10, "within_1ms": 0.8, "within_5ms": 0.9}
    assert server_rejections(after, after) == {"count": 0}
    # A bound between bucket edges counts up to the edge below it; none below: 0.
    assert bucket_fractions(before, after, {"a": 0.004, "b": 0.0005}) == {"count": 10, "a": 0.8, "b": 0.0}


def test_every_step_runs_against_a_real_server(model):
    app = make_client(model, max_batch_size=2, latency_budget_ms=400.0).app
    options = BenchOptions(
        budget_ms=400.0,
        search_level_s=0.5,
        level_s=0.5,
        min_search_requests=5,
        min_level_requests=10,
        search_steps=2,
        overhead_requests=8,
    )
    with live_server(app) as base:
        (result,) = bench_targets([make_target(base, "under test", options)], options)
    json.dumps(result)  # the report is JSON
    overhead = result["overhead_batch1"]
    assert overhead["requests_ok"] == 3  # 8 sent, the first 5 warm the connection
    assert 0 < overhead["model_ms_p50"] < overhead["client_e2e_ms_p50"]
    assert len(result["search"]) == 2 and result["capacity_rps"] >= 0
    if result["capacity_rps"] > 0:
        for name in ("half_capacity", "double_capacity"):
            step = result[name]
            assert step["requests"] >= 10 and sum(step["outcomes"].values()) == step["requests"]
            assert step["server_503"]["count"] == step["outcomes"].get("503", 0)
            assert step["server_200"]["count"] == step["outcomes"].get("200", 0)


def test_a_level_sized_for_n_requests_sends_n_even_when_the_product_rounds_below():
    rate = 19.635095590260786
    assert int(rate * (10 / rate)) == 9  # the float product is 9.999...
    assert arrival_count(rate, 10 / rate) == 10
    assert arrival_count(10.0, 0.95) == 9 and arrival_count(10.0, 1.0) == 10  # still rounded down
    assert arrival_count(0.1, 1.0) == 1  # at least one request


def test_a_variant_is_a_label_and_an_environment():
    assert parse_variant("auto:") == ("auto", {})
    assert parse_variant("ts:WORLDDRIVE_PLAN_RUNTIME=torchscript, WORLDDRIVE_TORCH_THREADS=1") == (
        "ts",
        {"WORLDDRIVE_PLAN_RUNTIME": "torchscript", "WORLDDRIVE_TORCH_THREADS": "1"},
    )
    for bad in ("no-colon", ":A=1", "x:A"):
        with pytest.raises(ValueError, match="--variant"):
            parse_variant(bad)

"""``worlddrive drive`` against a live server: a short fleet on streams and one stateless vehicle."""

from __future__ import annotations

import re

import httpx
import numpy as np
from live_server import live_server
from service_testkit import settings_for_tests

from service.app import create_app
from tools.loadtest.drive import DriveConfig, advance, format_report, run_fleet


def metric(base: str, name: str) -> float:
    text = httpx.get(f"{base}/metrics").text
    match = re.search(rf"^{re.escape(name)} (\S+)$", text, re.MULTILINE)
    assert match, name
    return float(match.group(1))


def test_a_short_fleet_drives_on_streams_and_deletes_them(model, tmp_path) -> None:
    app = create_app(settings_for_tests(data_dir=tmp_path, warmup=False), model=model)
    with live_server(app) as base:
        config = DriveConfig(url=base, vehicles=2, hz=2.0, episodes=1, duration_s=2.5)
        report = run_fleet(config, start_method="spawn")
        ticks = report["ticks"]
        assert report["mode"] == "streams" and report["episodes"] == 2 and ticks >= 2
        statuses = report["statuses"]
        assert statuses["200"] + statuses.get("0", 0) + statuses.get("503", 0) == ticks
        assert report["statuses"]["prime-409"] == 6  # three earlier frames per vehicle, each warming up
        assert report["streams"] == {"opened": 2, "deleted": 2, "reopened": 0}
        assert metric(base, "stream_active") == 0 and metric(base, "stream_created_total") == 2
        assert metric(base, 'stream_evictions_total{reason="deleted"}') == 2
        assert 0 <= report["driving"]["driving_score"] <= 1 and report["driving"]["episodes"] == 2
        latency = report["latency_ms"]
        assert 0 < latency["p50"] <= latency["p90"] <= latency["p99"] <= latency["max"]
        assert report["latency_ms_after_first_tick"]["max"] <= latency["max"]
        assert 0 <= report["missed_ticks"] <= ticks and len(report["per_vehicle"]) == 2
        timing = report["server_timing_ms"]
        assert timing["model"] > 0 and timing["server_total"] >= timing["model"]
        assert timing["overhead_pct_of_model"] is not None and report["client_cpu_ms_per_tick"] > 0
        streamed = report["upload_bytes_per_tick"]

        one = DriveConfig(url=base, vehicles=1, episodes=1, duration_s=1.5, stateless=True)
        stateless = run_fleet(one, start_method="spawn")
        assert stateless["mode"] == "stateless" and stateless["statuses"].get("200", 0) >= 1
        assert stateless["streams"]["opened"] == 0 and "prime-409" not in stateless["statuses"]
        assert stateless["upload_bytes_per_tick"] > 3 * streamed  # four frames against one
    table = format_report(report)
    assert "driving score" in table and "upload bytes per tick" in table


def test_the_previous_plan_advances_by_one_tick_and_no_plan_stands() -> None:
    straight = np.array([[2.0 * (i + 1), 0.0, 0.0] for i in range(8)])
    assert np.allclose(advance(straight), straight)  # a constant-speed straight plan is its own future
    assert np.allclose(advance(None), 0.0)
    turning = np.array([[float(i + 1), 0.0, 0.1 * (i + 1)] for i in range(8)])
    ahead = advance(turning)
    assert ahead.shape == (8, 3) and np.isclose(ahead[0, 2], 0.1)  # headings relative to the first pose


def test_drive_and_loadtest_fleet_mode_parse_to_the_same_fleet() -> None:
    from tools.loadtest.drive import config_from
    from worlddrive.cli import build_cli

    parser = build_cli().parser
    common = ["--url", "http://h:1", "--vehicles", "3", "--hz", "4", "--episodes", "2", "--stateless"]
    drive = parser.parse_args(["drive", *common, "--duration", "7", "--camera", "32x64"])
    fleet = parser.parse_args(["loadtest", *common, "--duration", "7", "--camera", "32x64"])
    expected = DriveConfig(
        url="http://h:1", vehicles=3, hz=4.0, episodes=2, duration_s=7.0, stateless=True, camera_size=(32, 64)
    )
    assert config_from(drive, drive.duration) == expected
    assert config_from(fleet, fleet.duration) == DriveConfig(**{**expected.__dict__, "k": 5})  # its --k

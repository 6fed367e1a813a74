"""The event-loop lag monitor on a real loop, and its part in /plan admission."""

from __future__ import annotations

import asyncio
import time

import pytest
from service_testkit import form, frame_files, make_client

from service.loop_lag import LoopLagMonitor


@pytest.mark.asyncio
async def test_a_blocked_loop_shows_as_lag_that_fades():
    seen: list[float] = []
    monitor = LoopLagMonitor(interval_s=0.002, window=5, on_change=seen.append)
    monitor.start()
    try:
        await asyncio.sleep(0.02)
        assert monitor.current() < 0.05
        time.sleep(0.12)  # the loop is stuck: the ticker's next wake-up is ~120 ms late
        await asyncio.sleep(0.004)
        assert monitor.current() >= 0.1 and max(seen) >= 0.1
        await asyncio.sleep(0.1)  # five quiet ticks later the stall is out of the window
        assert monitor.current() < 0.05
    finally:
        await monitor.stop()


def test_plan_deadlines_lose_the_loop_lag(model):
    # A loop lagging more than the whole budget: the request has already waited too long, so it is
    # refused at the entry check (even by an idle batcher), and the lag is exported.
    with make_client(model, warmup=False) as client:
        plans = client.app.state.plan_service
        assert client.post("/plan", files=frame_files(), data=form(k=1)).status_code == 200
        lagging = LoopLagMonitor(on_change=plans.metrics.loop_lag.set)
        lagging._recent.append(2 * plans.settings.latency_budget_ms / 1000)  # not started: it stays
        plans.loop_lag = lagging
        refused = client.post("/plan", files=frame_files(), data=form(k=1))
        assert refused.status_code == 503 and refused.json()["error"]["code"] == "deadline_unmeetable"
        assert "plan_event_loop_lag_seconds" in client.get("/metrics").text


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        LoopLagMonitor(interval_s=0)
    with pytest.raises(ValueError):
        LoopLagMonitor(window=0)

"""Arrival schedules: constant spacing, Poisson statistics, edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from tools.loadtest.arrivals import arrival_count, arrival_offsets


def test_constant_arrivals_are_evenly_spaced_within_the_duration() -> None:
    offsets = arrival_offsets(20.0, 10.0, "constant", np.random.default_rng(0))
    assert len(offsets) in (199, 200, 201)
    assert np.allclose(np.diff(offsets), 0.05)
    assert 0 <= offsets[0] < 0.05 and offsets[-1] < 10.0


def test_poisson_arrivals_have_the_rate_and_exponential_gaps() -> None:
    offsets = arrival_offsets(50.0, 200.0, "poisson", np.random.default_rng(1))
    assert abs(len(offsets) - 10_000) < 4 * np.sqrt(10_000)  # a Poisson count, 4 sigma
    gaps = np.diff(offsets)
    assert gaps.std() / gaps.mean() == pytest.approx(1.0, abs=0.05)  # exponential: CV 1
    assert np.all(gaps >= 0) and offsets[-1] < 200.0


def test_same_seed_same_schedule_and_zero_rate_is_empty() -> None:
    first = arrival_offsets(5.0, 3.0, "poisson", np.random.default_rng(7))
    second = arrival_offsets(5.0, 3.0, "poisson", np.random.default_rng(7))
    assert np.array_equal(first, second)
    assert len(arrival_offsets(0.0, 3.0, "constant", np.random.default_rng(0))) == 0


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown arrival process"):
        arrival_offsets(1.0, 1.0, "bursty", np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        arrival_offsets(-1.0, 1.0, "poisson", np.random.default_rng(0))


@pytest.mark.parametrize("process", ["constant", "poisson"])
def test_a_level_sized_for_n_requests_schedules_n_within_its_duration(process) -> None:
    rng = np.random.default_rng(3)
    for rate in (19.635095590260786, 0.7, 3.0, 41.3):
        for n in (1, 10, 200):
            offsets = arrival_offsets(rate, n / rate, process, rng)
            assert len(offsets) == n == arrival_count(rate, n / rate)
            assert np.all(np.diff(offsets) >= 0) and offsets[0] >= 0 and offsets[-1] < n / rate
    # Shorter than one gap: still one request, inside the level.
    (only,) = arrival_offsets(0.1, 2.0, process, rng)
    assert 0 <= only < 2.0


def test_poisson_gaps_have_the_mean_of_the_rate() -> None:
    gaps = np.diff(arrival_offsets(40.0, 100.0, "poisson", np.random.default_rng(5)))
    assert gaps.mean() == pytest.approx(1 / 40.0, rel=0.01)
    assert np.mean(gaps > 2 / 40.0) == pytest.approx(np.exp(-2), abs=0.02)  # exponential tail


def test_arrival_count_of_a_zero_rate_is_zero() -> None:
    assert arrival_count(0.0, 5.0) == 0
    with pytest.raises(ValueError):
        arrival_count(1.0, 0.0)

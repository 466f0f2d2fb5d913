import json
import multiprocessing

import pytest

from sotif.benchmarks.can import run
from sotif.errors import InputError


def test_bench_can_reports_round_trip_and_the_share_within_the_period():
    result = run(periods=60, paced=False)
    assert json.loads(json.dumps(result)) == result
    assert result["periods"] == 60 and result["period_ms"] == 33.0 and result["plant_clock"] == "lock-step"
    assert 0 < result["round_trip_ms_median"] <= result["round_trip_ms_p99"] <= result["round_trip_ms_max"]
    assert result["periods_without_state"] == 0 and result["interface_events"] == {}
    assert result["within_period_share"] >= 0.9          # lock-step on a shared machine: nearly all
    assert result["frames_per_period"] == 4.0            # one command, three state frames
    assert not multiprocessing.active_children()


def test_bench_can_on_the_plants_real_time_clock():
    result = run(periods=30, lockstep=False, paced=True)
    assert result["plant_clock"] == "real time" and result["frames_per_period"] >= 3.5
    # The controller waits for the plant's next tick: about one period, never two.
    assert result["round_trip_ms_median"] <= 2 * 33.0


def test_bench_can_needs_a_period():
    with pytest.raises(InputError, match="periods must be >= 1"):
        run(periods=0)

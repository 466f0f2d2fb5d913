"""Simulated time: the same inputs, config and seed give the same run whatever the machine's load."""

import os
import subprocess
import sys

import pytest

from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs, read_log
from sotif.runtime.loop import is_timing_field, without_timing
from sotif.runtime.report import run_summary
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.sanitation import SanitationScenario

SHORT = SanitationScenario(duration=1.0)   # 31 steps, the worker tracked and the supervisor deciding


def run_once(ensemble, path):
    with RunLog(path) as log:
        run_loop(ensemble, RunOptions(scenario=SHORT, progress=False), log, "/puadm")
    messages = [(topic, t, without_timing(m)) for topic, t, m in read_log(path)]
    return without_timing(run_summary(load_runs(path)["puadm"])), messages


@pytest.fixture
def cpu_burners():
    """A busy process per core for as long as the test holds it."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
    try:
        yield
    finally:
        for p in burners:
            p.kill()
            p.wait()


def test_the_timing_fields_are_the_wall_clock_ones():
    assert all(is_timing_field(k) for k in ("solve_ms", "step_ms", "stages_ms", "solve_ms_p99", "stage_ms_median",
                                            "timestamp"))
    assert not any(is_timing_field(k) for k in ("min_clearance_m", "t", "clearance_time_s", "over_budget"))


def test_two_runs_one_under_load_are_identical_apart_from_timing(tmp_path, request):
    with Ensemble.builtin() as ensemble:
        quiet_summary, quiet_messages = run_once(ensemble, tmp_path / "quiet.mcap")
        request.getfixturevalue("cpu_burners")
        loaded_summary, loaded_messages = run_once(ensemble, tmp_path / "loaded.mcap")
    assert quiet_summary == loaded_summary
    assert quiet_summary["fault_events"] == 0 and quiet_summary["transitions"]   # the supervisor did decide
    assert len(quiet_messages) == len(loaded_messages)
    for quiet, loaded in zip(quiet_messages, loaded_messages):
        assert quiet == loaded, quiet[0]

"""The issue's closed-loop claims with the built-in ensemble in the loop (the `make demo` job)."""

import pytest

from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import run_summary
from sotif.runtime.risk import MINIMAL_RISK_CONDITION
from sotif.runtime.session import RunOptions, run_loop


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    path = tmp_path_factory.mktemp("closed") / "run.mcap"
    with RunLog(path) as log:
        for planner in ("puadm", "baseline"):
            run_loop(Ensemble.builtin(), RunOptions(planner=planner, progress=False), log, f"/{planner}")
    return {name: run_summary(run) for name, run in load_runs(path).items()}


def test_the_workers_filtered_entropy_rises_when_bending_and_squatting(runs):
    for name, summary in runs.items():
        by_posture = summary["worker_entropy_by_posture"]
        low = max(by_posture[p]["mean_filtered_entropy"] for p in ("bending", "squatting") if p in by_posture)
        assert low > by_posture["back"]["mean_filtered_entropy"], name


def test_every_run_passes_with_d_req_or_stops_in_lane_before_the_worker(runs):
    for name, summary in runs.items():
        assert not summary["collision"], name
        if summary["passed"]:
            assert summary["min_lateral_clearance_m"] >= summary["required_clearance_m"], name
        else:
            assert summary["stopped_before_m"] > 0 and summary["final_state"] == MINIMAL_RISK_CONDITION, name
            assert summary["final_inside_right_line_m"] >= 0 and summary["final_inside_left_line_m"] >= 0, name
        assert summary["verdict"].startswith("passed" if summary["passed"] else "stopped"), name

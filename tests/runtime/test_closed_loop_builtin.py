"""The issue's closed-loop claims with the built-in ensemble in the loop (the `make demo` job)."""

import numpy as np
import pytest

from sotif.perception.ensemble import Ensemble
from sotif.runtime.demo import DEMO_RUNS
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import run_summary
from sotif.runtime.risk import MINIMAL_RISK, MINIMAL_RISK_CONDITION
from sotif.runtime.session import RunOptions, run_loop


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    path = tmp_path_factory.mktemp("closed") / "run.mcap"
    with RunLog(path) as log:
        for planner in ("puadm", "baseline"):
            run_loop(Ensemble.builtin(), RunOptions(planner=planner, progress=False), log, f"/{planner}")
    return {name: run_summary(run) for name, run in load_runs(path).items()}


def test_the_workers_entropy_rises_when_bending_and_squatting(runs):
    """Per frame, as Fig. 5 plots it: the filtered value lags by the tracker's smoothing and starts
    from a young track's, so over PUADM's few frames before the worker leaves the camera's view
    (it evades early now) the filtered means measure the filter's start, not the posture."""
    for name, summary in runs.items():
        by_posture = summary["worker_entropy_by_posture"]
        low = max(by_posture[p]["mean_raw_entropy"] for p in ("bending", "squatting") if p in by_posture)
        assert low > by_posture["back"]["mean_raw_entropy"], name


def test_puadm_evades_wider_than_the_baseline_and_neither_collides(runs):
    puadm, baseline = runs["puadm"], runs["baseline"]
    assert not puadm["collision"] and not baseline["collision"]
    assert baseline["min_lateral_clearance_m"] < puadm["min_lateral_clearance_m"]
    assert puadm["max_lateral_offset_m"] > baseline["max_lateral_offset_m"]


def test_every_verdict_follows_from_its_numbers_and_every_stop_is_inside_the_lane(runs):
    for name, summary in runs.items():
        if summary["passed"]:
            kept = summary["min_lateral_clearance_m"] >= summary["required_clearance_m"]
            assert summary["verdict"].startswith("passed the sanitation worker at"), name
            assert ("≥ d_req" if kept else "< d_req") in summary["verdict"], name
        if summary["final_state"] == MINIMAL_RISK_CONDITION:
            assert summary["final_speed_mps"] == 0.0, name
            assert summary["final_inside_right_line_m"] > 0 and summary["final_inside_left_line_m"] > 0, name


@pytest.fixture(scope="module")
def oncoming(tmp_path_factory):
    """The demo's third run: PUADM, the built-in ensemble, an oncoming car in the adjacent lane."""
    run = next(r for r in DEMO_RUNS if r.name == "puadm-oncoming")
    path = tmp_path_factory.mktemp("oncoming") / "run.mcap"
    with RunLog(path) as log:
        run_loop(Ensemble.builtin(), run.run_options(RunOptions(), progress=False), log, f"/{run.name}")
    return load_runs(path)[run.name]


@pytest.mark.slow
def test_with_an_oncoming_car_puadm_stops_in_its_lane_before_the_worker_and_holds(oncoming):
    summary = run_summary(oncoming)
    assert not summary["passed"] and not summary["collision"] and not summary["entered_occupied_lane"]
    assert summary["lane_departure_m"] == 0.0                          # never over a line
    assert summary["stopped_before_m"] > 0.5
    assert summary["final_state"] == MINIMAL_RISK_CONDITION
    assert summary["final_inside_right_line_m"] > 0 and summary["final_inside_left_line_m"] > 0
    assert summary["verdict"].startswith("stopped") and "inside the lane" in summary["verdict"]
    transitions = [s.state.transition for s in oncoming.steps if s.state.transition is not None]
    assert [t.target for t in transitions] == [MINIMAL_RISK, MINIMAL_RISK_CONDITION]
    assert "adjacent lane is occupied" in transitions[0].reason
    still = next(k for k, s in enumerate(oncoming.steps) if s.state.state == MINIMAL_RISK_CONDITION)
    held = np.array([[s.vehicle.u, s.vehicle.X] for s in oncoming.steps[still:]])
    # The condition is entered at speed <= standstill_mps (0.05 m/s), the stop still settling by
    # millimetres; from the next step the brake holds the vehicle: no creeping.
    assert held[0, 0] <= 0.05 and held[1:, 0].max() < 1e-3 and np.ptp(held[1:, 1]) < 1e-3

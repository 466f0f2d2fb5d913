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

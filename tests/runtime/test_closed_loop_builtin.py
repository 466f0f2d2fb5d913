"""The issue's closed-loop claims with the built-in ensemble in the loop (the `make demo` job)."""

import pytest

from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import run_summary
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


def test_puadm_evades_with_a_metre_of_clearance_and_the_baseline_keeps_less(runs):
    puadm, baseline = runs["puadm"], runs["baseline"]
    assert not puadm["collision"]
    assert puadm["min_lateral_clearance_m"] >= 1.0
    assert baseline["min_lateral_clearance_m"] < puadm["min_lateral_clearance_m"]
    assert puadm["max_lateral_offset_m"] > baseline["max_lateral_offset_m"]

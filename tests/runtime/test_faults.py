"""Fault injection wraps the ensemble's members and the planner for one run; it never changes them,
so one ensemble serves several runs (``sotif demo``'s two planners) with their own faults."""

import html
import json

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.perception.ensemble import Ensemble
from sotif.runtime.demo import DEMO_RUNS, run_demo
from sotif.runtime.faults import Fault, FaultInjector
from sotif.runtime.log import RunLog, read_log
from sotif.runtime.loop import Budgets, LoopConfig
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.sanitation import SanitationScenario

SHORT = SanitationScenario(duration=0.5)   # 16 steps
RELAXED = LoopConfig(budgets=Budgets(render_ms=1e4, perception_ms=1e4, tracking_ms=1e4, planning_ms=1e4,
                                     member_deadline_ms=1e4))
IMAGE = np.zeros((192, 320, 3), np.uint8)


def injector(*faults):
    return FaultInjector([Fault.parse(f) for f in faults])


@pytest.fixture
def ensemble(person_model):
    with Ensemble.from_paths([person_model] * 3) as e:
        yield e


def test_member_faults_wrap_a_view_of_the_ensemble(ensemble):
    faults = injector("member_raise@0-2:1")
    run = faults.ensemble(ensemble)
    assert run is not ensemble and run.member_names == ensemble.member_names
    assert len({id(m) for m in ensemble.members}) == 1                  # the ensemble's members are its own
    faults.set_step(2)
    assert [f.kind for f in run.tolerant_member_candidates(IMAGE)[1]] == ["raised"]
    assert ensemble.tolerant_member_candidates(IMAGE)[1] == []
    faults.set_step(3)
    assert run.tolerant_member_candidates(IMAGE)[1] == []


def test_without_member_faults_the_ensemble_is_used_as_it_is(ensemble):
    assert injector("corrupt_frame@1-2", "mpc_failure@3").ensemble(ensemble) is ensemble
    with pytest.raises(InputError, match="fault names member 3 but the ensemble has 3"):
        injector("member_nan@1:3", "member_raise@1:7").ensemble(ensemble)


class RecordingPlanner:
    road = "the road"

    def __init__(self):
        self.time_budget_s = 0.033
        self.budgets = []

    def step(self, ego_state, objects, target_speed=None, time_budget_s=None):
        self.budgets.append(time_budget_s)
        return "plan"


def test_an_mpc_failure_tightens_the_budget_of_its_steps_only():
    planner = RecordingPlanner()
    faults = injector("mpc_failure@2-3")
    run = faults.planner(planner)
    assert run.road == "the road"
    for step in range(5):
        faults.set_step(step)
        assert run.step(None, [], 10.0) == "plan"
    assert planner.budgets == [None, None, 1e-9, 1e-9, None] and planner.time_budget_s == 0.033
    assert injector("member_raise@2").planner(planner) is planner


def test_one_ensemble_serves_runs_with_different_faults(ensemble, tmp_path):
    with RunLog(tmp_path / "run.mcap") as log:
        faulty = run_loop(ensemble, RunOptions(scenario=SHORT, loop=RELAXED, progress=False,
                                               faults=(Fault.parse("member_raise@0-15:1"),)), log, "/a")
        clean = run_loop(ensemble, RunOptions(scenario=SHORT, loop=RELAXED, progress=False), log, "/b")
    assert all(any("member 1 raised" in f.message for f in s.faults) for s in faulty.steps)
    assert not any(s.faults for s in clean.steps)
    assert all(s.objects.detected.tolist() == [3] for s in clean.steps)


def test_the_demo_runs_every_demo_run_on_one_ensemble(ensemble, tmp_path):
    options = RunOptions(scenario=SHORT, loop=RELAXED, faults=(Fault.parse("member_nan@3-5:2"),))
    summary = run_demo(tmp_path / "demo", ensemble, options=options, cases=(), progress=False)
    assert set(summary["runs"]) == {"puadm", "baseline", "puadm-oncoming"}
    for planner in ("puadm", "baseline", "puadm-oncoming"):
        events = [m for topic, _, m in read_log(tmp_path / "demo" / "run.mcap") if topic == f"/{planner}/events"]
        assert sum("member 2 invalid_output" in e["message"] for e in events) == 3, planner


def test_replay_of_a_demo_log_rebuilds_its_scripted_cases(ensemble, tmp_path):
    """The scripted cases carry no perception to log: the demo logs which ones it ran (scenario,
    solver, MPC settings) and replay runs them again, so its report has the same case section."""
    from sotif.cli import main
    from sotif.runtime.log import log_scripted_cases

    options = RunOptions(scenario=SHORT, loop=RELAXED)
    run_demo(tmp_path / "demo", ensemble, options=options, runs=DEMO_RUNS[:1], cases=(1,), progress=False)
    assert log_scripted_cases(tmp_path / "demo" / "run.mcap")["numbers"] == [1]
    assert main(["replay", str(tmp_path / "demo" / "run.mcap"), "--out", str(tmp_path / "replayed")]) == 0
    original, replayed = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("demo", "replayed"))
    assert set(replayed["cases"]) == {"1"}
    for planner in ("baseline", "puadm"):
        kept = {k: v for k, v in original["cases"]["1"][planner].items() if "_ms" not in k}
        assert {k: replayed["cases"]["1"][planner][k] for k in kept} == kept
    assert (tmp_path / "replayed" / "cases" / "case1").is_dir()
    assert html.escape("The scenario's scripted cases") in (tmp_path / "replayed" / "report.html").read_text()

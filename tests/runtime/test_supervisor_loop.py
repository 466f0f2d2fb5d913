"""The supervisor in the closed loop: a degraded run returns to nominal, the manoeuvre ends at
standstill in the lane and stays there, and calibrated thresholds change what the planner does."""

import json

import numpy as np

from sotif.cli import main
from sotif.perception.ensemble import Ensemble
from sotif.planning.vehicle import IU, IX
from sotif.runtime.faults import Fault
from sotif.runtime.log import load_runs
from sotif.runtime.loop import LoopConfig
from sotif.runtime.risk import DEGRADED, MINIMAL_RISK, MINIMAL_RISK_CONDITION, NOMINAL, RiskConfig
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.sanitation import SanitationScenario


def states_of(summary):
    return [s.state_name for s in summary.steps]


def test_a_degraded_run_returns_to_nominal(person_model):
    """Two of three members failing raise E* (eq 4) and with it E_pe over ``elevated``; once they
    answer again, the filtered E* settles and the slowing down (E_pl from the bounds it leans on) is
    over, the supervisor returns to nominal after calm_steps."""
    risk = RiskConfig(elevated=0.29, recover_margin=0.02, calm_steps=5)
    faults = tuple(Fault.parse(f) for f in ("member_raise@4-9:1", "member_raise@4-9:2"))
    with Ensemble.from_paths([person_model] * 3) as ensemble:
        summary = run_loop(ensemble, RunOptions(scenario=SanitationScenario(duration=2.5), faults=faults,
                                                loop=LoopConfig(risk=risk), progress=False), None)
    transitions = [s.transition for s in summary.steps if s.transition is not None]
    assert [(t.source, t.target) for t in transitions] == [(NOMINAL, DEGRADED), (DEGRADED, NOMINAL)]
    assert "for 5 steps" in transitions[1].reason
    degraded = [s.target_speed for s in summary.steps if s.state_name == DEGRADED]
    assert degraded == sorted(degraded, reverse=True) and degraded[-1] < 15.0   # ramping down
    assert states_of(summary)[-1] == NOMINAL


def test_the_manoeuvre_ends_at_standstill_inside_the_lane_and_stays_there(person_model):
    risk = RiskConfig(fault_window_steps=10, faults_for_minimal_risk=3)
    scenario = SanitationScenario(ego_speed=6.0, duration=4.0)
    with Ensemble.from_paths([person_model] * 3) as ensemble:
        summary = run_loop(ensemble, RunOptions(scenario=scenario, faults=(Fault.parse("member_nan@2-4:0"),),
                                                loop=LoopConfig(risk=risk), progress=False), None)
    states = states_of(summary)
    assert states.index(MINIMAL_RISK) == 4 and states[-1] == MINIMAL_RISK_CONDITION
    x = np.array([s.state for s in summary.steps])
    decel = -np.diff(x[:, IU]) / scenario.dt
    assert decel.max() <= 3.0 * 1.05                                  # nothing in the way: comfortable
    still = states.index(MINIMAL_RISK_CONDITION)
    # The condition is entered at speed <= standstill_mps (0.05 m/s), the last braking step still
    # to come; from the next step the brake holds the vehicle: no creeping.
    assert x[still, IU] <= 0.05
    assert x[still + 1:, IU].max() < 1e-3 and np.ptp(x[still + 1:, IX]) < 1e-3   # held: no creeping
    assert all(s.plan.status == "minimal_risk" for s in summary.steps[4:])
    road, half_w = scenario.road, 1.85 / 2
    assert (road.lane_line(0) < x[:, 5] - half_w).all() and (x[:, 5] + half_w < road.lane_line(1)).all()


def test_calibrated_thresholds_change_the_planners_behaviour(person_model, tmp_path):
    """The person model's E* is ~1.9: a thresholds file that calls it high makes PUADM plan around a
    person-sized, widened field; one that calls it low, the class's field: a different trajectory."""
    paths = {}
    for name, thresholds in (("high", [1.2, 1.6]), ("low", [2.5, 3.0])):
        file = tmp_path / f"{name}.json"
        file.write_text(json.dumps({"thresholds": thresholds, "score": "sotif"}))
        out = tmp_path / name
        assert main(["run", "--models", str(person_model), str(person_model), str(person_model),
                     "--thresholds-file", str(file), "--duration", "1.0", "--out", str(out), "--quiet"]) == 0
        paths[name] = load_runs(out / "run.mcap")["puadm"]
    levels = {name: {tr.level for s in run.steps for tr in s.tracks.tracks} for name, run in paths.items()}
    assert levels == {"high": {2}, "low": {0}}
    high, low = (np.array([s.plan.trajectory for s in paths[n].steps]) for n in ("high", "low"))
    assert np.abs(high - low).max() > 0.05                             # the plans differ

"""How long a run lasts (docs/fidelity.md, the scenario space): a set ``duration`` exactly;
unset, until the outcome is settled (every key actor passed 2 s ago, or the ego standing 2 s),
at least 5 s and at most 20 s. And the pass PUADM makes after holding for an oncoming car."""

import math

import numpy as np
import pytest

from sotif.planning.vehicle import IU
from sotif.scenario.base import MAX_DURATION_S, MIN_DURATION_S, SETTLED_S
from sotif.scenario.closed_loop import run_case
from sotif.scenario.registry import build_scenario
from sotif.scenario.summary import STANDSTILL_MPS

SCENARIO = "sanitation-worker"


def run(case, planners=("puadm",), **params):
    scenario = build_scenario(SCENARIO, params)
    records = run_case(scenario, case, planners)
    return scenario, records, {name: scenario.summarise(r) for name, r in records.items()}


def steps_of(seconds, dt=0.033):
    return math.ceil(seconds / dt - 1e-9)


def test_table_ii_runs_are_settled_by_5_s_and_keep_their_length():
    _, _, summaries = run(3, ("baseline", "puadm"))
    for s in summaries.values():
        assert s["passed"] is True and s["pass_time_s"] < MIN_DURATION_S - SETTLED_S
        assert s["steps"] == steps_of(MIN_DURATION_S) == 152


def test_a_set_duration_is_exact_even_mid_pass():
    _, _, summaries = run(4, ego_speed=8.0, adjacent="oncoming", duration=3.0)
    assert summaries["puadm"]["steps"] == steps_of(3.0) and summaries["puadm"]["passed"] is False


def test_a_pass_held_for_the_oncoming_car_is_seen_through_and_keeps_d_req():
    # y0 0.9 m, a certain worker, 10 m/s, oncoming car: the body has to touch the lane line to
    # keep d_req. PUADM used to set off on a lane freed 0.03 s before the pass window, find it
    # occupied 8.5 m before the worker, stop too late and be released at 10.7 m/s with 4.6 m to
    # go: 0.46 m of 0.5 m. It now slows almost to a standstill behind the worker, sets off once the
    # car has gone by and passes after 6 s, which the fixed 5 s cut off alongside the worker:
    # neither passed nor stopped.
    params = dict(ego_speed=10.0, y0=0.9, adjacent="oncoming")
    _, _, cut = run(4, **params, duration=5.0)
    assert cut["puadm"]["passed"] is False and cut["puadm"]["stopped_before_m"] is None
    _, records, settled = run(4, **params)
    s = settled["puadm"]
    assert s["passed"] is True and s["clearance_met"] is True and s["entered_occupied_lane"] is False
    assert s["min_lateral_clearance_m"] >= 0.55 and s["required_clearance_m"] == 0.5
    assert s["pass_time_s"] > MIN_DURATION_S and s["collision"] is False
    assert records["puadm"].states[:, IU].min() < 1.0
    # It ends 2 s after the ego's rear end is past the worker, beyond the 5 s floor.
    assert steps_of(MIN_DURATION_S) < s["steps"] < steps_of(MAX_DURATION_S)


def test_a_run_standing_before_the_worker_ends_2_s_into_the_standstill():
    # The worker steps to the lane centre while the oncoming car occupies the adjacent lane.
    scenario, records, summaries = run(4, ego_speed=8.0, y0=0.9, worker_lateral_speed=0.5, adjacent="oncoming")
    s = summaries["puadm"]
    assert s["passed"] is False and s["stopped_before_m"] > 0 and s["collision"] is False
    record = records["puadm"]
    speed = np.append(record.states[:, IU], record.final_state[IU])
    standing = speed < STANDSTILL_MPS
    since = len(standing) - np.argmin(standing[::-1])   # the first step of the final standstill
    end = len(record) * scenario.dt
    assert end >= MIN_DURATION_S - 1e-9
    assert end - since * scenario.dt == pytest.approx(SETTLED_S, abs=scenario.dt)


def test_a_standstill_settles_a_run_only_where_it_is_held():
    """The closed loop asks with ``held`` true only in the minimal-risk condition: a vehicle standing
    before the worker that may set off again (a planner's stop) runs on to the upper bound, a held
    one ends SETTLED_S into its standstill, never before MIN_DURATION_S; a set duration has no end."""
    scenario = build_scenario(SCENARIO, {})
    standing = np.zeros(6)                      # at X 0, 30 m short of the worker, speed 0
    dt = scenario.dt

    def end_of(held):
        ends = scenario.run_end()
        return next(k * dt for k in range(1, scenario.max_steps + 1) if ends(k * dt, standing, held))

    assert end_of(False) == pytest.approx(MAX_DURATION_S, abs=dt)
    assert end_of(True) == pytest.approx(MIN_DURATION_S, abs=dt)
    late, held_from = scenario.run_end(), steps_of(4.0)      # held from 4 s on: ends 2 s later
    end = next(k for k in range(1, scenario.max_steps + 1) if late(k * dt, standing, k >= held_from))
    assert (end - held_from) * dt == pytest.approx(SETTLED_S, abs=dt)
    assert build_scenario(SCENARIO, {"duration": 3.0}).run_end() is None

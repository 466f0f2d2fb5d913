"""The supervisor's hand-over when PUADM cannot pass with d_req: the planner reports it (the
adjacent lane occupied, the object within its stop profile's distance) and the supervisor starts
the minimal-risk manoeuvre with that reason, whatever the risk numbers say."""

import math

import numpy as np
import pytest

from sotif.planning.mpc import MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.planner import make_planner
from sotif.planning.vehicle import VehicleModel
from sotif.runtime.loop import cannot_pass_reason
from sotif.runtime.risk import MINIMAL_RISK, NOMINAL, RiskTerms, Supervisor

EGO = np.array([15.0, 0, 0, 0, 0, 0])   # 15 m/s on the lane centre at X = 0


@pytest.fixture(scope="module")
def problem():
    return MPCProblem(VehicleModel(dt=0.033))


def worker(x, y=-1.0, level=0):
    return PlanningObject("person", x, y, 0.0, 0.0, level, track_id=1)


def car(x, lane_y=3.5):
    return PlanningObject("car", x, lane_y, math.pi, 15.0, 0, track_id=2)


def plan(problem, objects, kind="puadm"):
    return make_planner(kind, problem=problem, time_budget_s=None).step(EGO, objects)


def test_puadmcannot_pass_reason_a_worker_in_reach_only_with_the_adjacent_lane_occupied(problem):
    # 1 m right of the centre a person needs 0.3 + 0.5 m beside it and the body 1.85 m: 0.05 m more
    # than the lane's 1.75 m left of the centre. 24 m ahead is inside the 28 m of a 4 m/s² stop.
    assert plan(problem, [worker(24.0), car(60.0)]).cannot_pass
    assert not plan(problem, [worker(24.0)]).cannot_pass                 # the adjacent lane is free
    assert not plan(problem, [worker(24.0), car(60.0, lane_y=7.0)]).cannot_pass   # off the road
    assert not plan(problem, [worker(45.0), car(90.0)]).cannot_pass      # not yet within the stop
    assert not plan(problem, [worker(24.0, y=-2.3), car(60.0)]).cannot_pass   # beside the lane: room
    assert not plan(problem, [worker(24.0), car(60.0)], "baseline").cannot_pass   # holds nothing


def test_the_supervisor_starts_the_manoeuvre_with_the_planners_reason(problem):
    result = plan(problem, [worker(24.0), car(60.0)])
    reason = cannot_pass_reason(result)
    assert "adjacent lane is occupied" in reason and "d_req" in reason
    calm = Supervisor(15.0)
    assert calm.step(0.0, RiskTerms(), cannot_pass=cannot_pass_reason(plan(problem, [worker(24.0)]))) is None
    assert calm.state == NOMINAL
    supervisor = Supervisor(15.0)
    transition = supervisor.step(0.0, RiskTerms(), cannot_pass=reason)   # no risk at all
    assert supervisor.state == MINIMAL_RISK and transition.reason == reason
    assert supervisor.target_speed() == 0.0

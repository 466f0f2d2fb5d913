import math

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning.field import Road, potential_field
from sotif.planning.mpc import MPCConfig, MPCProblem, RealtimeSolver, ReferenceSolver, make_solver
from sotif.planning.objects import PlanningObject
from sotif.planning.planner import STATUS_FALLBACK, STATUS_OK, make_planner
from sotif.planning.vehicle import IU, IX, IY, EgoState, VehicleModel, VehiclePlant

CRUISE = np.array([15.0, 0, 0, 0, 0, 0])
WORKER = PlanningObject("person", 30.0, -1.0, 0.0, 1.0, 2)


@pytest.fixture(scope="module")
def problem():
    return MPCProblem(VehicleModel())


def _params(problem, objects=(WORKER,), aware=True, x0=CRUISE, u_prev=(0.0, 0.0)):
    rows, _ = problem.object_rows(objects, aware)
    return problem.parameters(x0, u_prev, 0.0, 15.0, Road(), rows), len(rows)


def test_field_residuals_square_to_eq_13_along_the_prediction(problem):
    p, n = _params(problem)
    z = problem.scaled(np.tile([200.0, 0.02], (problem.config.control_horizon, 1)))
    states, r = problem.functions(n).rollout(z, p)
    r = r.ravel()
    sl = problem.residual_slices(n)
    field_cost = r[sl["field"]] @ r[sl["field"]] + r[sl["road"]] @ r[sl["road"]]
    dt = problem.model.dt
    expected = sum(potential_field(states[IX, k], states[IY, k], [WORKER], Road(), t=k * dt)
                   for k in range(1, problem.config.horizon + 1))
    assert field_cost == pytest.approx(float(expected), rel=1e-9)
    assert sum(s.stop - s.start for s in sl.values()) == r.size


def test_real_time_iterations_converge_to_the_reference_optimum(problem):
    # Every cost term is a squared residual, so repeated Gauss-Newton QPs at fixed parameters
    # converge to IPOPT's optimum of the same problem.
    p, n = _params(problem)
    u_prev = np.zeros(2)
    z0 = np.zeros(problem.nz)
    ref = ReferenceSolver(problem).solve(n, p, z0, u_prev)
    assert ref.ok
    rt = RealtimeSolver(problem)
    z = z0
    for _ in range(15):
        out = rt.solve(n, p, z, u_prev)
        assert out.ok
        z = out.z
    # Within 1 N and 1e-5 rad: the scaled unknowns agree to 1e-3.
    np.testing.assert_allclose(z, ref.z, atol=1e-3)
    # The plan evades left (positive steering) at the first step and respects the bounds.
    assert problem.inputs(z)[0, 1] > 0
    assert abs(problem.inputs(z)[0, 1]) <= problem.config.steer_rate + 1e-9


def test_unknown_solver_is_an_input_error(problem):
    with pytest.raises(InputError):
        make_solver("fastest", problem)
    with pytest.raises(InputError):
        make_planner("aggressive")
    with pytest.raises(InputError):
        MPCConfig(horizon=10, control_horizon=11)


def test_step_result_carries_the_plan_and_risk_signals(problem):
    planner = make_planner("puadm", problem=problem, time_budget_s=None)
    close = PlanningObject("person", 10.0, -1.0, 0.0, 1.0, 2)
    res = planner.step(EgoState(15.0), [close])
    assert res.status == STATUS_OK and res.ok and res.fallback_reason is None
    assert res.predicted_states.shape == (problem.config.horizon + 1, 6)
    assert res.predicted_inputs.shape == (problem.config.horizon, 2)
    np.testing.assert_allclose(res.predicted_states[0], CRUISE)
    assert res.cost_terms["field"] > 0 and res.cost == pytest.approx(sum(res.cost_terms.values()))
    assert 0 < res.constraint_activity <= 1  # the steering-rate bound is active at the onset
    assert res.solve_ms > 0 and res.step_ms >= res.solve_ms


def test_uncertainty_level_changes_puadm_but_not_the_baseline(problem):
    low = PlanningObject("traffic_cone", 30.0, -1.0, 0.0, 1.0, 0)
    high = PlanningObject("traffic_cone", 30.0, -1.0, 0.0, 1.0, 2)
    steer = {}
    for kind in ("baseline", "puadm"):
        for obj in (low, high):
            planner = make_planner(kind, problem=problem, time_budget_s=None)
            steer[kind, obj.level] = planner.step(CRUISE, [obj]).predicted_inputs[-1, 1]
    assert steer["baseline", 0] == pytest.approx(steer["baseline", 2])
    assert steer["puadm", 2] > steer["puadm", 0] + 1e-3


def test_target_speed_lets_a_supervisor_slow_the_vehicle(problem):
    planner = make_planner("puadm", problem=problem, time_budget_s=None)
    plant = VehiclePlant()
    x = CRUISE.copy()
    for _ in range(60):
        res = planner.step(x, [], target_speed=10.0)
        assert res.ok
        x = plant.step(x, res.command)
    assert x[IU] < 13.5
    assert abs(x[IY]) < 0.01


def _assert_brakes_in_lane(res, planner):
    assert res.status == STATUS_FALLBACK and not res.ok
    mpc = planner.problem.config
    assert res.F_xT == pytest.approx(-mpc.force_rate)  # first step of the ramp to -m·decel
    assert abs(res.delta_f) <= mpc.steer_rate
    assert math.isnan(res.cost)


def test_time_budget_exceeded_falls_back_with_the_reason(problem):
    planner = make_planner("puadm", problem=problem, time_budget_s=1e-9)
    res = planner.step(CRUISE, [WORKER])
    _assert_brakes_in_lane(res, planner)
    assert "time budget exceeded" in res.fallback_reason
    assert np.isfinite(res.predicted_states).all()
    # Repeated fallbacks ramp the brake to -m·decel and hold it.
    for _ in range(30):
        res = planner.step(CRUISE, [WORKER])
    assert res.F_xT == pytest.approx(-problem.model.params.mass * planner.fallback.decel)


def test_invalid_ego_state_falls_back_instead_of_raising(problem):
    planner = make_planner("baseline", problem=problem)
    res = planner.step([15.0, math.nan, 0, 0, 0, 0], [WORKER])
    _assert_brakes_in_lane(res, planner)
    assert "invalid input" in res.fallback_reason
    res = planner.step(CRUISE, ["not an object"])
    assert res.status == STATUS_FALLBACK and "PlanningObject" in res.fallback_reason
    res = planner.step(CRUISE, [WORKER], target_speed=-3.0)
    assert res.status == STATUS_FALLBACK and "target speed" in res.fallback_reason


@pytest.mark.parametrize("solver", ["realtime", "reference"])
def test_solver_error_and_infeasibility_fall_back(problem, solver, monkeypatch):
    planner = make_planner("puadm", solver, problem=problem, time_budget_s=None)
    # A previous input far outside the bounds makes the rate constraints unsatisfiable.
    planner.reset(u_prev=(1e6, 0.0))
    res = planner.step(CRUISE, [WORKER])
    assert res.status == STATUS_FALLBACK
    assert res.fallback_reason.startswith("QP" if solver == "realtime" else "NLP")

    def broken(*args, **kwargs):
        raise RuntimeError("boom")
    planner.reset()
    monkeypatch.setattr(planner.solver, "solve", broken)
    res = planner.step(CRUISE, [WORKER])
    _assert_brakes_in_lane(res, planner)
    assert res.fallback_reason == "solver error: RuntimeError: boom"


def test_objects_beyond_capacity_are_dropped_farthest_first():
    problem = MPCProblem(VehicleModel(), MPCConfig(max_objects=2))
    planner = make_planner("puadm", problem=problem, time_budget_s=None)
    objects = [PlanningObject("traffic_cone", 20.0 + 10 * i, -1.5, level=0) for i in range(4)]
    res = planner.step(CRUISE, objects)
    assert res.ok and res.dropped_objects == 2
    rows, dropped = problem.object_rows(objects, True)
    assert dropped == 2 and rows[:, 0].tolist() == [20.0, 30.0]

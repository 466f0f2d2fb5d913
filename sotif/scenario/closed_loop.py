"""The closed loop, kept apart from the planner and the plant: perception source → planner → plant.

A perception source (:class:`~sotif.scenario.base.PerceptionSource`) is any callable
``source(t, ego_state) -> Sequence[PlanningObject]``: a scenario's scripted cases here, the
ensemble in the runtime.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from sotif.planning.mpc import MPCConfig, MPCProblem
from sotif.planning.planner import PLANNERS, Planner, make_planner
from sotif.planning.vehicle import VehicleModel, VehiclePlant
from sotif.scenario.base import PerceptionSource, Scenario, ScriptedPerception
from sotif.scenario.record import Plan, RunInfo, RunRecord, Step, VehicleState


def simulate(planner: Planner, plant: VehiclePlant, source: PerceptionSource, x0, steps: int, info: RunInfo,
             target_speed: float | None = None,
             ends: Callable[[float, np.ndarray, bool], bool] | None = None) -> RunRecord:
    """Run ``steps`` steps of Δt = ``plant.dt`` from state ``x0``, or fewer where ``ends(t, state,
    True)``, asked after each step with the time and state reached, says the run is over (a
    scripted run's standstill settles it, as it always has: no supervisor holds it); the record is
    named after the planner."""
    x = np.asarray(x0, dtype=float).copy()
    record = RunRecord(planner.name, info)
    for k in range(steps):
        t = k * plant.dt
        result = planner.step(x, list(source(t, x)), target_speed)
        record.steps.append(Step(t=t, plan=Plan.of(result), vehicle=VehicleState.of(t, x)))
        x = plant.step(x, result.command)
        if ends is not None and ends((k + 1) * plant.dt, x, True):
            break
    record.final_state = x
    return record


def make_problem(scenario: Scenario, config: MPCConfig | None = None) -> MPCProblem:
    return MPCProblem(VehicleModel(dt=scenario.dt), config)


def run_case(scenario: Scenario, case: int, planners: Sequence[str] = PLANNERS, solver: str = "realtime",
             time_budget_s: float | None = None, problem: MPCProblem | None = None) -> dict[str, RunRecord]:
    """Closed-loop runs of the scenario's scripted case ``case`` for each planner (sharing one MPC
    problem)."""
    scripted = scenario.scripted_case(case)
    problem = problem or make_problem(scenario)
    plant = VehiclePlant(problem.model.params, scenario.dt)
    records = {}
    for name in planners:
        planner = make_planner(name, solver, road=scenario.road, problem=problem,
                               target_speed=scenario.ego_speed, time_budget_s=time_budget_s)
        planner.prepare((0, 1))
        source = ScriptedPerception(scenario, scripted.label, problem.model.params)
        info = RunInfo(name, planner.solver.name, scenario.dt, scenario.name, scenario.params(), case=scripted.number)
        records[name] = simulate(planner, plant, source, scenario.initial_state(), scenario.max_steps, info,
                                 ends=scenario.run_end(problem.model.params))
    return records

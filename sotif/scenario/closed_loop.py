"""The closed loop, kept apart from the planner and the plant: perception source → planner → plant.

A perception source is any callable ``source(t, ego_state) -> Sequence[PlanningObject]`` (the
scripted cases here; the ensemble in the runtime). It receives the ego state so that it can model
what a sensor on the vehicle sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from sotif.planning.objects import PlanningObject
from sotif.planning.planner import Planner, PlanResult
from sotif.planning.vehicle import NX, VehiclePlant


class PerceptionSource(Protocol):
    def __call__(self, t: float, ego_state: np.ndarray) -> Sequence[PlanningObject]: ...


@dataclass
class Trace:
    """One closed-loop run. Row k of ``states`` is the state at ``t[k]``, when ``commands[k]`` was
    planned from ``objects[k]``; ``final_state`` is the state after the last command."""

    t: np.ndarray
    states: np.ndarray
    commands: np.ndarray
    final_state: np.ndarray
    solve_ms: np.ndarray
    solve_cpu_ms: np.ndarray
    step_ms: np.ndarray
    status: list[str]
    fallback_reasons: list[str | None]
    objects: list[list[PlanningObject]] = field(repr=False)
    planner: str = ""
    solver: str = ""

    @property
    def fallback_steps(self) -> int:
        return sum(s != "ok" for s in self.status)


def simulate(planner: Planner, plant: VehiclePlant, source: PerceptionSource, x0, steps: int,
             target_speed: float | None = None) -> Trace:
    """Run ``steps`` steps of Δt = ``plant.dt`` from state ``x0``."""
    dt = plant.dt
    x = np.asarray(x0, dtype=float).copy()
    states = np.zeros((steps, NX))
    commands = np.zeros((steps, 2))
    solve_ms = np.zeros(steps)
    solve_cpu_ms = np.zeros(steps)
    step_ms = np.zeros(steps)
    status, reasons, seen = [], [], []
    for k in range(steps):
        t = k * dt
        objects = list(source(t, x))
        result: PlanResult = planner.step(x, objects, target_speed)
        states[k] = x
        commands[k] = result.command
        solve_ms[k] = result.solve_ms
        solve_cpu_ms[k] = result.solve_cpu_ms
        step_ms[k] = result.step_ms
        status.append(result.status)
        reasons.append(result.fallback_reason)
        seen.append(objects)
        x = plant.step(x, result.command)
    return Trace(np.arange(steps) * dt, states, commands, x, solve_ms, solve_cpu_ms, step_ms, status, reasons, seen,
                 planner.name, planner.solver.name)

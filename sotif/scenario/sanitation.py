"""The sanitation-worker scenario of Section V.B and its four perception cases (Fig. 9).

A straight two-lane road (the ego vehicle in the right lane, centred on Y = 0, Y to the left), the
ego vehicle at 15 m/s, a sanitation worker ``x0`` = 30 m ahead and ``y0`` = 1 m to the right of
the lane centre, walking forward at 1 m/s; Δt = 0.033 s (Table II). The perception input is
scripted per case; class switches happen at a fixed time, when the nominal (constant-speed) ego
vehicle would be ``switch_gap_m`` behind the worker, so both planners get the same stream.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from sotif.errors import InputError
from sotif.planning.field import Road
from sotif.planning.mpc import MPCConfig, MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.planner import PLANNERS, make_planner
from sotif.planning.vehicle import IPHI, IX, IY, VehicleModel, VehicleParams, VehiclePlant
from sotif.scenario.closed_loop import Trace, simulate

EVASION_THRESHOLD_M = 0.1   # lateral offset from the lane centre that counts as evading


@dataclass(frozen=True)
class SanitationScenario:
    """Table II's scenario; every field can be overridden (SI units)."""

    ego_speed: float = 15.0        # v_e, m/s (also the MPC's reference speed)
    x0: float = 30.0               # worker ahead of the ego CG at t = 0, m
    y0: float = 1.0                # worker to the right of the lane centre, m
    worker_speed: float = 1.0      # v_p, m/s, walking along the road
    lane_width: float = 3.5        # w_l, m
    dt: float = 0.033              # Δt, s
    duration: float = 5.0          # s
    worker_radius: float = 0.3     # body radius for clearance and collision, m

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"scenario parameter {f.name} must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.ego_speed < 0:
            raise InputError(f"ego speed must be >= 0 m/s, got {self.ego_speed}")
        if self.worker_speed < 0:
            raise InputError(f"worker speed must be >= 0 m/s, got {self.worker_speed}")
        if self.ego_speed <= self.worker_speed:
            raise InputError(f"ego speed ({self.ego_speed} m/s) must exceed the worker's ({self.worker_speed} m/s) "
                             "for the ego vehicle to reach the worker")
        if self.lane_width <= 0:
            raise InputError(f"lane width must be > 0 m, got {self.lane_width}")
        if self.x0 <= 0:
            raise InputError(f"worker distance x0 must be > 0 m, got {self.x0}")
        for name in ("dt", "duration"):
            if getattr(self, name) <= 0:
                raise InputError(f"{name} must be > 0 s, got {getattr(self, name)}")
        if self.worker_radius < 0:
            raise InputError(f"worker radius must be >= 0 m, got {self.worker_radius}")

    @classmethod
    def from_mapping(cls, values: Mapping, source: str = "scenario config") -> "SanitationScenario":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InputError(f"unknown scenario parameter(s) {', '.join(unknown)} "
                             f"(expected {', '.join(sorted(known))})", source=source)
        return cls(**values)

    @classmethod
    def from_file(cls, path: str | Path, overrides: Mapping | None = None) -> "SanitationScenario":
        """A JSON object of scenario fields; ``overrides`` (e.g. from the command line) win."""
        path = Path(path)
        try:
            values = json.loads(path.read_text())
        except OSError as exc:
            raise InputError(f"cannot read scenario config: {exc.strerror}", source=str(path)) from None
        except json.JSONDecodeError as exc:
            raise InputError(f"not valid JSON ({exc.msg})", source=str(path), line=exc.lineno) from None
        if not isinstance(values, dict):
            raise InputError("scenario config must be a JSON object", source=str(path))
        return cls.from_mapping({**values, **(overrides or {})}, source=str(path))

    @property
    def road(self) -> Road:
        return Road(lane_width=self.lane_width, lanes=2)

    @property
    def steps(self) -> int:
        return math.ceil(self.duration / self.dt - 1e-9)

    def worker_position(self, t) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        return self.x0 + self.worker_speed * t, np.full(t.shape, -self.y0)

    def time_at_gap(self, gap: float) -> float:
        """When the nominal ego vehicle (at ``ego_speed``) is ``gap`` metres behind the worker."""
        return max(self.x0 - gap, 0.0) / (self.ego_speed - self.worker_speed)

    def initial_state(self) -> np.ndarray:
        return np.array([self.ego_speed, 0.0, 0.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class Case:
    """What perception reports about the worker: a class (switching once at a gap) and a level."""

    number: int
    description: str
    first_class: str
    level: int
    second_class: str | None = None
    switch_gap_m: float | None = None

    def switch_time(self, scenario: SanitationScenario) -> float | None:
        return None if self.switch_gap_m is None else scenario.time_at_gap(self.switch_gap_m)

    def class_at(self, t: float, scenario: SanitationScenario) -> str:
        switch = self.switch_time(scenario)
        return self.first_class if switch is None or t < switch else self.second_class


CASES: Mapping[int, Case] = {
    1: Case(1, "person misclassified as a traffic cone mid-run; high entropy throughout",
            "person", 2, "traffic_cone", switch_gap_m=15.0),
    2: Case(2, "traffic cone, filtered class turns to person only as the ego draws level; high entropy throughout",
            "traffic_cone", 2, "person", switch_gap_m=0.0),
    3: Case(3, "person, high entropy", "person", 2),
    4: Case(4, "person, low entropy", "person", 0),
}


def get_case(number) -> Case:
    try:
        return CASES[int(number)]
    except (KeyError, TypeError, ValueError):
        raise InputError(f"unknown case {number!r} (expected one of {', '.join(map(str, CASES))})") from None


class ScriptedPerception:
    """The perception stream of one case: the worker's true position with the scripted class and
    level, reported until the worker is behind the ego vehicle's rear end (a forward sensor with a
    tracker that holds the object while it is alongside)."""

    def __init__(self, scenario: SanitationScenario, case: Case, vehicle: VehicleParams | None = None):
        self.scenario = scenario
        self.case = case
        self._rear = (vehicle or VehicleParams()).length / 2

    def __call__(self, t: float, ego_state) -> list[PlanningObject]:
        sc = self.scenario
        wx, wy = sc.worker_position(t)
        if wx + sc.worker_radius < ego_state[IX] - self._rear:
            return []
        return [PlanningObject(self.case.class_at(t, sc), float(wx), float(wy), 0.0, sc.worker_speed,
                               self.case.level, track_id=1)]


# ---------------------------------------------------------------------------------- running
def make_problem(scenario: SanitationScenario, config: MPCConfig | None = None) -> MPCProblem:
    return MPCProblem(VehicleModel(dt=scenario.dt), config)


def run_case(scenario: SanitationScenario, case: Case, planners: Sequence[str] = PLANNERS,
             solver: str = "realtime", time_budget_s: float | None = None,
             problem: MPCProblem | None = None) -> dict[str, Trace]:
    """Closed-loop runs of ``case`` for each planner (sharing one MPC problem)."""
    problem = problem or make_problem(scenario)
    plant = VehiclePlant(problem.model.params, scenario.dt)
    traces = {}
    for name in planners:
        planner = make_planner(name, solver, road=scenario.road, problem=problem,
                               target_speed=scenario.ego_speed, time_budget_s=time_budget_s)
        planner.prepare((0, 1))
        source = ScriptedPerception(scenario, case, problem.model.params)
        traces[name] = simulate(planner, plant, source, scenario.initial_state(), scenario.steps)
    return traces


# ---------------------------------------------------------------------------------- metrics
def _ego_frame(trace: Trace, scenario: SanitationScenario) -> tuple[np.ndarray, np.ndarray]:
    """The worker's position in the ego body frame at every step."""
    wx, wy = scenario.worker_position(trace.t)
    dx, dy = wx - trace.states[:, IX], wy - trace.states[:, IY]
    phi = trace.states[:, IPHI]
    return dx * np.cos(phi) + dy * np.sin(phi), -dx * np.sin(phi) + dy * np.cos(phi)


def _quantile(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 4) if len(values) else None


def summarize(trace: Trace, scenario: SanitationScenario, vehicle: VehicleParams | None = None) -> dict:
    """The per-planner numbers of ``summary.json`` (distances in m, times in s and ms).

    ``min_distance_m`` is between the ego body (a rectangle) and the worker's body (a disc), 0 on
    contact; ``min_lateral_clearance_m`` is the lateral gap between the two bodies while they
    overlap along the road (negative: they overlap laterally too), null if they never do;
    ``evasion_onset_s`` is when the lateral offset first exceeds 0.1 m, null if it never does.
    """
    vehicle = vehicle or VehicleParams()
    half_l, half_w = vehicle.length / 2, vehicle.width / 2
    radius = scenario.worker_radius
    along, across = _ego_frame(trace, scenario)
    outside = np.hypot(np.maximum(np.abs(along) - half_l, 0.0), np.maximum(np.abs(across) - half_w, 0.0))
    alongside = np.abs(along) <= half_l + radius
    gaps = np.abs(across[alongside]) - half_w - radius
    offset = trace.states[:, IY] - scenario.road.lane_centre(0)
    evading = np.flatnonzero(np.abs(offset) > EVASION_THRESHOLD_M)
    wx, _ = scenario.worker_position(trace.t)
    passed = np.flatnonzero(trace.states[:, IX] >= wx)
    return {
        "max_lateral_offset_m": round(float(np.abs(offset).max()), 4),
        "min_distance_m": round(float(max(outside.min() - radius, 0.0)), 4),
        "min_lateral_clearance_m": round(float(gaps.min()), 4) if gaps.size else None,
        "evasion_onset_s": round(float(trace.t[evading[0]]), 4) if evading.size else None,
        "collision": bool((outside < radius).any()),
        "solve_ms_median": _quantile(trace.solve_ms, 50),
        "solve_ms_p99": _quantile(trace.solve_ms, 99),
        "step_ms_median": _quantile(trace.step_ms, 50),
        "step_ms_p99": _quantile(trace.step_ms, 99),
        "lateral_offset_at_pass_m": round(float(offset[passed[0]]), 4) if passed.size else None,
        "pass_time_s": round(float(trace.t[passed[0]]), 4) if passed.size else None,
        "fallback_steps": trace.fallback_steps,
        "steps": len(trace.t),
        "solver": trace.solver,
    }


def max_lateral_deviation(a: Trace, b: Trace) -> float:
    """Largest lateral distance between two runs on the same time grid."""
    n = min(len(a.t), len(b.t))
    return float(np.abs(a.states[:n, IY] - b.states[:n, IY]).max())


def case_summary(scenario: SanitationScenario, case: Case) -> dict:
    switch = case.switch_time(scenario)
    return {
        "number": case.number,
        "description": case.description,
        "classes": [c for c in (case.first_class, case.second_class) if c],
        "level": case.level,
        "class_switch_s": None if switch is None else round(switch, 4),
    }

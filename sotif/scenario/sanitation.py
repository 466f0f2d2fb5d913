"""The sanitation-worker scenario of Section V.B, its four perception cases (Fig. 9) and its world.

A straight two-lane road (the ego vehicle in the right lane, centred on Y = 0, Y to the left; the
adjacent lane left of it; a paved ``shoulder`` right of it, 0 m by default), the ego vehicle at
15 m/s, a sanitation worker ``x0`` = 30 m ahead and ``y0`` = 1 m to the right of the lane centre,
walking forward at 1 m/s; Δt = 0.033 s (Table II). The perception input is scripted per case;
class switches happen at a fixed time, when the nominal (constant-speed) ego vehicle would be
``switch_gap_m`` behind the worker, so both planners get the same stream.

Beyond Table II's point (issue #11, the scenario space): from ``step_in_at`` the worker steps
sideways at ``worker_lateral_speed`` towards ``worker_stop_y`` (the lane centre by default) and
stays there, the paper's motivating hazard of a person moving into the lane; and a car may drive
in the adjacent lane (``adjacent``: ``same`` direction as the ego vehicle or ``oncoming``), at
``adjacent_speed``, starting ``adjacent_gap`` ahead of the worker's start ``x0``.

Rendered, the worker changes posture on a script (upright with the back to the vehicle, then
bending and squatting over the work, as the tester did in the paper's videos), which is what makes
the built-in ensemble uncertain (the paper's Fig. 5); cones on the shoulder beyond the right road
edge make "traffic cone" a plausible label.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sotif.errors import InputError
from sotif.planning.vehicle import VehicleParams
from sotif.scenario.base import LaneScenario, ReportTable, ScriptedCase
from sotif.scenario.record import ActorState, RunRecord
from sotif.scenario.summary import entropy_by_posture
from sotif.synth.world import CONE_SIZE, POSTURES, VEHICLE_SIZE

WORKER = 1                      # the worker's actor ident
ADJACENT = 2                    # the adjacent vehicle's actor ident
ADJACENT_MODES = ("none", "same", "oncoming")
FIRST_SHOULDER_CONE = 10        # the first shoulder cone's ident

# (start time s, posture)
DEFAULT_POSTURES: tuple[tuple[float, str], ...] = ((0.0, "back"), (0.6, "bending"), (1.2, "squatting"))
SHOULDER_CONES_X: tuple[float, ...] = (18.0, 26.0, 42.0, 50.0)
SHOULDER_CONE_OUTSIDE_M = 0.6   # beyond the right road edge


@dataclass(frozen=True)
class SanitationScenario(LaneScenario):
    """Table II's scenario; every field can be overridden (SI units)."""

    name: ClassVar[str] = "sanitation-worker"
    title: ClassVar[str] = "the sanitation worker"
    parameter_help: ClassVar[dict[str, str]] = {
        "ego_speed": "ego speed and MPC reference speed, m/s", "x0": "worker ahead of the ego vehicle at t = 0, m",
        "y0": "worker to the right of the lane centre, m", "worker_speed": "worker walking speed along the road, m/s",
        "lane_width": "lane width, m", "dt": "time step, s",
        "duration": "simulated time, s; unset, a scripted run goes on until its outcome is settled "
                    "(5 to 20 s: passed the worker or standing 2 s) and the closed loop runs 5 s",
        "worker_radius": "worker's body radius for clearance and collision, m",
        "worker_lateral_speed": "worker's sideways speed towards worker_stop_y from step_in_at, m/s",
        "step_in_at": "when the worker starts stepping sideways, s", "worker_stop_y":
        "where the sideways step ends, to the right of the lane centre like y0 (on the road), m",
        "adjacent": "a car in the adjacent lane: none, same (direction as the ego) or oncoming",
        "adjacent_speed": "the adjacent car's speed, m/s", "adjacent_gap":
        "where the adjacent car starts, ahead of the worker's start x0 (negative: behind it), m",
        **LaneScenario.parameter_help}
    parameter_choices: ClassVar[dict[str, tuple[str, ...]]] = {"adjacent": ADJACENT_MODES}

    ego_speed: float = 15.0        # v_e, m/s (also the MPC's reference speed)
    x0: float = 30.0               # worker ahead of the ego CG at t = 0, m
    y0: float = 1.0                # worker to the right of the lane centre, m
    worker_speed: float = 1.0      # v_p, m/s, walking along the road
    lane_width: float = 3.5        # w_l, m
    dt: float = 0.033              # Δt, s
    duration: float | None = None  # s; None: until the outcome is settled (base.MIN_DURATION_S ... MAX_DURATION_S)
    worker_radius: float = 0.3     # body radius for clearance and collision, m
    postures: tuple[tuple[float, str], ...] = DEFAULT_POSTURES   # the rendered worker's script
    shoulder_cones: bool = True
    worker_lateral_speed: float = 0.0   # m/s, sideways towards worker_stop_y (0: Table II's straight walk)
    step_in_at: float = 0.0        # s, when the sideways step starts
    worker_stop_y: float = 0.0     # m right of the lane centre (like y0) where it ends: the centre
    adjacent: str = "none"         # a car in the adjacent lane: "none", "same" or "oncoming"
    adjacent_speed: float = 15.0   # m/s
    adjacent_gap: float = 30.0     # m from the worker's x0 to the car's start along X (> 0: ahead)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.worker_speed < 0:
            raise InputError(f"worker speed must be >= 0 m/s, got {self.worker_speed}")
        if self.ego_speed <= self.worker_speed:
            raise InputError(f"ego speed ({self.ego_speed} m/s) must exceed the worker's ({self.worker_speed} m/s) "
                             "for the ego vehicle to reach the worker")
        if self.x0 <= 0:
            raise InputError(f"worker distance x0 must be > 0 m, got {self.x0}")
        if self.worker_radius < 0:
            raise InputError(f"worker radius must be >= 0 m, got {self.worker_radius}")
        if not isinstance(self.shoulder_cones, bool):
            raise InputError(f"shoulder_cones must be true or false, got {self.shoulder_cones!r}")
        try:
            postures = tuple((float(t), str(p)) for t, p in self.postures)
        except (TypeError, ValueError):
            raise InputError("the posture script must be a list of [start time s, posture]") from None
        if not postures or postures[0][0] > 0.0:
            raise InputError("the posture script must start at t = 0")
        times = [t for t, _ in postures]
        if times != sorted(times):
            raise InputError("posture script times must increase")
        for _, posture in postures:
            if posture not in POSTURES:
                raise InputError(f"unknown posture {posture!r}; expected one of {', '.join(POSTURES)}")
        object.__setattr__(self, "postures", postures)
        for name in ("worker_lateral_speed", "adjacent_speed"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.step_in_at < 0:
            raise InputError(f"step_in_at must be >= 0 s (the run starts at 0), got {self.step_in_at}")
        road = self.road
        if not road.right_edge + self.worker_radius <= -self.worker_stop_y <= road.left_edge - self.worker_radius:
            raise InputError(f"worker_stop_y {self.worker_stop_y} m puts the worker off the road (the body must "
                             f"lie between {-road.right_edge:g} m right and {road.left_edge:g} m left of the "
                             "lane centre)")
        if self.adjacent not in ADJACENT_MODES:
            raise InputError(f"unknown adjacent mode {self.adjacent!r} (expected one of {', '.join(ADJACENT_MODES)})")

    def worker_position(self, t) -> tuple[np.ndarray, np.ndarray]:
        """The worker's (X, Y) at ``t``: walking along the road, and from ``step_in_at`` stepping
        sideways towards ``worker_stop_y`` until it is reached."""
        t = np.asarray(t, dtype=float)
        start, stop = -self.y0, -self.worker_stop_y
        stepped = np.minimum(self.worker_lateral_speed * np.maximum(t - self.step_in_at, 0.0), abs(stop - start))
        return self.x0 + self.worker_speed * t, start + math.copysign(1.0, stop - start) * stepped

    def worker_velocity(self, t: float) -> tuple[float, float]:
        """The worker's (dX/dt, dY/dt) at ``t``."""
        start, stop = -self.y0, -self.worker_stop_y
        stepping = (self.worker_lateral_speed > 0 and t >= self.step_in_at
                    and self.worker_lateral_speed * (t - self.step_in_at) < abs(stop - start))
        return self.worker_speed, math.copysign(self.worker_lateral_speed, stop - start) if stepping else 0.0

    def adjacent_vehicle(self, t: float) -> ActorState | None:
        """The car in the adjacent lane at ``t`` (on its lane centre), None without one."""
        if self.adjacent == "none":
            return None
        heading = 0.0 if self.adjacent == "same" else math.pi
        x = self.x0 + self.adjacent_gap + math.cos(heading) * self.adjacent_speed * t
        return ActorState(ADJACENT, "car", x, self.road.lane_centre(1), heading=heading, speed=self.adjacent_speed,
                          radius=VEHICLE_SIZE["car"][1] / 2, name="adjacent vehicle")

    def time_at_gap(self, gap: float) -> float:
        """When the nominal ego vehicle (at ``ego_speed``) is ``gap`` metres behind the worker."""
        return max(self.x0 - gap, 0.0) / (self.ego_speed - self.worker_speed)

    def posture_at(self, t: float) -> str:
        current = self.postures[0][1]
        for start, posture in self.postures:
            if t >= start:
                current = posture
        return current

    def actors(self, t: float) -> list[ActorState]:
        wx, wy = self.worker_position(t)
        vx, vy = self.worker_velocity(t)
        actors = [ActorState(WORKER, "person", float(wx), float(wy), heading=math.atan2(vy, vx) if vx or vy else 0.0,
                             speed=math.hypot(vx, vy), radius=self.worker_radius, key=True,
                             name="sanitation worker", posture=self.posture_at(t), look="sanitation")]
        adjacent = self.adjacent_vehicle(t)
        if adjacent is not None:
            actors.append(adjacent)
        if self.shoulder_cones:
            y = self.road.right_edge - SHOULDER_CONE_OUTSIDE_M
            actors += [ActorState(FIRST_SHOULDER_CONE + i, "traffic_cone", x, y, radius=CONE_SIZE[0] / 2)
                       for i, x in enumerate(SHOULDER_CONES_X)]
        return actors

    # --------------------------------------------------------------------------- open loop
    @property
    def case_numbers(self) -> tuple[int, ...]:
        return tuple(CASES)

    def scripted_case(self, number: int) -> ScriptedCase:
        case = get_case(number)
        switch = case.switch_time(self)
        markers = () if switch is None else ((switch, f"class switch ({case.first_class} → {case.second_class})"),)
        return ScriptedCase(case.number, case.description, lambda t, actor: (case.class_at(t, self), case.level),
                            markers, case_summary(self, case))

    # --------------------------------------------------------------------------------- run
    def markers(self) -> list[tuple[float, str]]:
        return [(t, posture) for t, posture in self.postures if t > 0]

    def summarise(self, record: RunRecord, vehicle: VehicleParams | None = None) -> dict:
        summary = super().summarise(record, vehicle)
        if record.has_perception:
            summary["worker_entropy_by_posture"] = entropy_by_posture(record, WORKER)
        return summary

    def report_tables(self, summaries: Mapping[str, dict]) -> list[ReportTable]:
        rows = [[name, p, v["frames"], v["mean_filtered_entropy"], v["mean_raw_entropy"], v["traffic_cone_share"]]
                for name, s in summaries.items() for p, v in s.get("worker_entropy_by_posture", {}).items()]
        if not rows:
            return []
        return [ReportTable("The worker by posture", ("run", "posture", "frames", "mean filtered E*",
                                                      "mean per-frame E*", "share labelled traffic_cone"), rows)]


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


def case_summary(scenario: SanitationScenario, case: Case) -> dict:
    switch = case.switch_time(scenario)
    return {
        "number": case.number,
        "description": case.description,
        "classes": [c for c in (case.first_class, case.second_class) if c],
        "level": case.level,
        "class_switch_s": None if switch is None else round(switch, 4),
    }

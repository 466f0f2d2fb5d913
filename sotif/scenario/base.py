"""What a scenario is: the :class:`Scenario` protocol, and :class:`LaneScenario`, a base for scenarios
on the straight synthetic road that supplies everything but the actors and the scripted cases.

Two frames meet here. The planning frame has the ego lane centred on Y = 0 (the planner's
:class:`~sotif.planning.field.Road`); the synthetic world's road is centred on y = 0 with lanes
counted from the right (:class:`~sotif.synth.world.Road`). A scenario states its actors in the
planning frame and alone knows the shift to the world (:meth:`Scenario.to_world`), so the loop,
the log, the report and the plots never see it.
"""

from __future__ import annotations

import json
import math
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from sotif.errors import InputError
from sotif.planning.field import Road
from sotif.planning.objects import PlanningObject, field_heading
from sotif.planning.occupancy import OCCUPIED_DISTANCE_M
from sotif.planning.vehicle import IU, IX, VehicleParams
from sotif.scenario.geometry import ego_pose, is_past, to_ego
from sotif.scenario.record import ActorState, RunRecord
from sotif.scenario.summary import STANDSTILL_MPS, clearance_summary
from sotif.synth import world as synth

# A scenario without a set ``duration`` runs until its outcome is settled (docs/fidelity.md, the
# scenario space): every key actor passed SETTLED_S ago, or the ego standing still (the summary's
# standstill) behind one for SETTLED_S, in the closed loop only in the minimal-risk condition;
# never shorter than MIN_DURATION_S (the 5 s every run used to take, so that Table II's runs and
# figures and the demo's settled runs are what they were) nor longer than MAX_DURATION_S.
MIN_DURATION_S = 5.0
SETTLED_S = 2.0
MAX_DURATION_S = 20.0


class PerceptionSource(Protocol):
    """What the planner is told each step; it gets the ego state, to model a sensor on the vehicle."""

    def __call__(self, t: float, ego_state: np.ndarray) -> Sequence[PlanningObject]: ...


# What scripted perception reports about one key actor at time t: (class name, eq 5 level).
Label = Callable[[float, ActorState], tuple[str, int]]


@dataclass(frozen=True)
class ScriptedCase:
    """An open-loop case: what scripted perception reports (``label``), the moments worth marking on
    the time plots (time, text), and what ``summary.json`` records about the case."""

    number: int
    description: str
    label: Label
    markers: tuple[tuple[float, str], ...] = ()
    summary: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ReportTable:
    """A table a scenario adds to the run report."""

    caption: str
    header: tuple[str, ...]
    rows: list[list[Any]]


class Scenario(Protocol):
    """Everything the simulation, the online loop, the log, the report and the benchmarks ask of a
    scenario. Positions are in the planning frame; build one with
    :func:`sotif.scenario.registry.build_scenario`."""

    name: ClassVar[str]                  # the registered name (``sotif run --scenario NAME``)
    title: ClassVar[str]                 # for people: "the sanitation worker"
    parameter_help: ClassVar[dict[str, str]]   # what each parameter means, with its unit (CLI help)
    parameter_choices: ClassVar[dict[str, tuple[str, ...]]]   # the values a text parameter allows
    dt: float                            # Δt, s

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "scenario config") -> Scenario:
        """Validated parameters → scenario; bad ones raise InputError naming ``source`` and the key."""

    @classmethod
    def from_file(cls, path: str | Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
        """A JSON object of parameters; ``overrides`` (e.g. from the command line) win."""

    def params(self) -> dict[str, Any]:
        """The parameters as JSON values: ``from_mapping(params())`` rebuilds the scenario."""

    @property
    def steps(self) -> int:
        """How many steps a run takes: all of them with a set duration; the fewest with none
        (what the closed loop runs), a scripted run going on until :meth:`run_end` says."""

    @property
    def max_steps(self) -> int:
        """The most steps a run may take (what the resource limits check)."""

    @property
    def road(self) -> Road: ...

    @property
    def ego_speed(self) -> float:
        """The nominal speed (the planners' reference), m/s."""

    def initial_state(self) -> np.ndarray: ...

    def actors(self, t: float) -> list[ActorState]:
        """Every actor's true state at ``t``; ``key`` marks those the summary is about."""

    # --- open loop: scripted perception
    @property
    def case_numbers(self) -> tuple[int, ...]: ...

    def scripted_case(self, number: int) -> ScriptedCase:
        """Case ``number``; an unknown one raises InputError."""

    # --- the rendered world
    @property
    def world_road(self) -> synth.Road: ...

    def world_actors(self, t: float) -> list[synth.Actor]:
        """What the synthetic camera sees at ``t``, in the world frame."""

    def to_world(self, x, y) -> tuple:
        """Planning-frame points in the world frame."""

    # --- a run
    def markers(self) -> list[tuple[float, str]]:
        """Moments of the scenario's own script worth marking on a closed-loop run's time plots."""

    def run_end(self, vehicle: VehicleParams | None = None) -> Callable[[float, np.ndarray, bool], bool] | None:
        """For a run without a set duration: ``ends(t, state, held)``, called after every step with
        the time and state reached and whether a standstill there is held for good (a scripted
        run's always; the closed loop's in the minimal-risk condition only), True once the run is
        over; None with a set duration."""

    def summarise(self, record: RunRecord, vehicle: VehicleParams | None = None) -> dict[str, Any]:
        """The numbers ``summary.json`` holds for one run of this scenario."""

    def report_tables(self, summaries: Mapping[str, dict]) -> list[ReportTable]:
        """Tables the run report adds, from the runs' summaries (by run name)."""


def on_road(actor: ActorState, road: Road) -> bool:
    """Whether any of the actor's body lies between the road's edges (the shoulder included)."""
    return road.right_edge < actor.y + actor.radius and actor.y - actor.radius < road.left_edge


class ScriptedPerception:
    """The perception stream of a scripted case: every key actor at its true position and motion
    with the class and level ``label`` gives, and every other actor on the road (traffic, such as
    a car in the adjacent lane) as what it is, with certainty (level 0); each until it is behind
    the ego vehicle's rear end (a forward sensor with a tracker that holds the object while it is
    alongside; traffic until it is too far behind to occupy the adjacent lane). Actors off the
    road (the shoulder cones beyond its edge) are left out, as the paper's scripted cases have
    only the worker."""

    def __init__(self, scenario: Scenario, label: Label, vehicle: VehicleParams | None = None):
        self.scenario = scenario
        self.label = label
        self._rear = (vehicle or VehicleParams()).length / 2

    def __call__(self, t: float, ego_state) -> list[PlanningObject]:
        out = []
        road = self.scenario.road
        for actor in self.scenario.actors(t):
            # Traffic stays reported while it may still occupy the adjacent lane (a side or rear
            # radar's reach): dropped at the rear bumper, a car just gone by freed the lane for
            # PUADM while the outcome measure still counted it as occupying it.
            behind = OCCUPIED_DISTANCE_M if not actor.key else self._rear + actor.radius
            if actor.x < ego_state[IX] - behind or not (actor.key or on_road(actor, road)):
                continue
            cls, level = self.label(t, actor) if actor.key else (actor.cls, 0)
            # Scripted perception knows the true motion, consistent by construction; the field's
            # heading still follows the planner's gate (a person stepping in keeps a lane-aligned field).
            out.append(PlanningObject(cls, actor.x, actor.y, field_heading(actor.heading, actor.speed), actor.speed,
                                      level, track_id=actor.ident, course=actor.heading))
        return out


@dataclass(frozen=True)
class LaneScenario:
    """Base of a scenario on the synthetic straight road: a frozen dataclass of its parameters.

    A subclass adds its parameters as fields (it needs ``ego_speed``, ``lane_width``, ``dt`` and
    ``duration``; ``shoulder``, the paved shoulder's width right of the ego lane, is this base's),
    sets ``name`` and ``title`` and implements :meth:`actors`, :attr:`case_numbers` and
    :meth:`scripted_case`; it may extend :meth:`__post_init__` (calling this one first) with its own
    checks. Every ``float`` field must be a finite number.
    """

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    parameter_help: ClassVar[dict[str, str]] = {"shoulder": "paved shoulder right of the ego lane, m"}
    parameter_choices: ClassVar[dict[str, tuple[str, ...]]] = {}   # a text parameter's allowed values
    lanes: ClassVar[int] = 2             # the ego vehicle drives in the rightmost

    shoulder: float = 0.0                # m; the road's right edge (eq 12) is the shoulder's outer edge

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in fields(self):
            value = getattr(self, f.name)
            if hints[f.name] is not float and not (hints[f.name] == float | None and value is not None):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"scenario parameter {f.name} must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.ego_speed < 0:
            raise InputError(f"ego speed must be >= 0 m/s, got {self.ego_speed}")
        if self.shoulder < 0:
            raise InputError(f"shoulder must be >= 0 m, got {self.shoulder}")
        if self.lane_width <= 0:
            raise InputError(f"lane width must be > 0 m, got {self.lane_width}")
        for name in ("dt", "duration"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise InputError(f"{name} must be > 0 s, got {getattr(self, name)}")

    # ----------------------------------------------------------------------------- parameters
    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "scenario config"):
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InputError(f"unknown scenario parameter(s) {', '.join(unknown)} "
                             f"(expected {', '.join(sorted(known))})", source=source)
        return cls(**values)

    @classmethod
    def from_file(cls, path: str | Path, overrides: Mapping[str, Any] | None = None):
        """A JSON object of scenario parameters; ``overrides`` (e.g. from the command line) win."""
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

    def params(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    # ------------------------------------------------------------------------------- planning
    @property
    def road(self) -> Road:
        return Road(lane_width=self.lane_width, lanes=self.lanes, shoulder=self.shoulder)

    @property
    def steps(self) -> int:
        return math.ceil((MIN_DURATION_S if self.duration is None else self.duration) / self.dt - 1e-9)

    @property
    def max_steps(self) -> int:
        return math.ceil((MAX_DURATION_S if self.duration is None else self.duration) / self.dt - 1e-9)

    def initial_state(self) -> np.ndarray:
        return np.array([self.ego_speed, 0.0, 0.0, 0.0, 0.0, 0.0])

    # -------------------------------------------------------------------------- rendered world
    @property
    def world_road(self) -> synth.Road:
        return synth.Road(lanes=self.lanes, lane_width=self.lane_width)

    def to_world(self, x, y) -> tuple:
        return x, y + self.world_road.lane_centre(0)

    def world_actors(self, t: float) -> list[synth.Actor]:
        out = []
        for a in self.actors(t):
            x, y = self.to_world(a.x, a.y)
            out.append(synth.Actor(a.cls, x, y, heading=a.heading, posture=a.posture or "facing",
                                   look=a.look or "casual", ident=a.ident))
        return out

    # ------------------------------------------------------------------------------------ run
    def markers(self) -> list[tuple[float, str]]:
        return []

    def run_end(self, vehicle: VehicleParams | None = None) -> Callable[[float, np.ndarray, bool], bool] | None:
        return None if self.duration is not None else _SettledOutcome(self, vehicle or VehicleParams())

    def summarise(self, record: RunRecord, vehicle: VehicleParams | None = None) -> dict[str, Any]:
        return clearance_summary(record, self, vehicle)

    def report_tables(self, summaries: Mapping[str, dict]) -> list[ReportTable]:
        return []


class _SettledOutcome:
    """The end of a run without a set duration (:data:`SETTLED_S`): called after every step with
    the time and state reached. "Passed" is the summary's (the ego's rear end beyond the key
    actor's body), and so is standing still. A held-then-released pass, PUADM waiting for the
    oncoming car and then setting off round the worker, is thus seen through: with a fixed 5 s it
    ended alongside the worker (26 runs of the default grid neither passed nor stopped). A standstill
    settles the run only where ``held`` says it is for good: in the closed loop, the minimal-risk
    condition's, so that a manoeuvre still stopping (or rolling on inside a lane) is seen to its
    rest, and a stop the planner may leave again is not taken for an outcome."""

    def __init__(self, scenario: LaneScenario, vehicle: VehicleParams):
        self.scenario = scenario
        self.half_length = vehicle.length / 2
        self.passed: set[int] = set()
        self.since: float | None = None    # when the outcome last became settled

    def __call__(self, t: float, state: np.ndarray, held: bool) -> bool:
        X, Y, phi = ego_pose(state)
        keys = [a for a in self.scenario.actors(t) if a.key]
        for actor in keys:
            along, _ = to_ego(actor.x, actor.y, X, Y, phi)
            if is_past(along, self.half_length, actor.radius):
                self.passed.add(actor.ident)
        settled = all(a.ident in self.passed for a in keys) or (held and float(state[IU]) < STANDSTILL_MPS)
        self.since = (self.since if self.since is not None else t) if settled else None
        return t >= MAX_DURATION_S - 1e-9 or (t >= MIN_DURATION_S - 1e-9 and self.since is not None
                                               and t - self.since >= SETTLED_S - 1e-9)

"""One record of a run: typed messages per step, the shape every stage writes and reads.

A closed-loop simulation (:func:`sotif.scenario.closed_loop.simulate`), the online loop and a
run log read back all give a :class:`RunRecord`: a :class:`RunInfo` and one :class:`Step` per
planning step. Each message is a dataclass that names its log topic; the JSON schemas, the log
writer and the log reader (:mod:`sotif.runtime.log`) are derived from these definitions by
:func:`json_schema`, :func:`to_json` and :func:`from_json`, so nothing here is written twice.

Field metadata: ``"json"`` renames a field in the JSON form (``class``, ``from`` are Python
keywords); ``"schema"`` adds JSON-schema keywords. A field whose default is ``None`` is left out of
the JSON form while it is ``None``. A dataclass with a ``TITLE`` gives its schema (also where it is
nested) that title, the name a reader such as Foxglove knows a message type by.
"""

from __future__ import annotations

import base64
import binascii
import enum
import functools
import math
import numbers
import operator
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any, ClassVar

import numpy as np

from sotif.errors import InputError
from sotif.outputs import jsonable
from sotif.planning.planner import PlanResult
from sotif.planning.vehicle import IX, IY, NX
from sotif.quantify.scores import DEFAULT_SCORE
from sotif.quantify.types import rounded

JSON = dict[str, Any]


# ------------------------------------------------------------------------------------ codec
@functools.cache
def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _json_name(f) -> str:
    return f.metadata.get("json", f.name)


def _required(f) -> bool:
    return f.default is MISSING and f.default_factory is MISSING


def _optional_inner(tp) -> Any | None:
    """``X`` of ``X | None``, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _type_schema(tp) -> JSON:
    inner = _optional_inner(tp)
    if inner is not None:
        schema = _type_schema(inner)
        return {**schema, "type": [schema["type"], "null"]} if "type" in schema else {}
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0])}
    if origin is dict:
        values = _type_schema(args[1])
        return {"type": "object", **({"additionalProperties": values} if values else {})}
    if is_dataclass(tp):
        return _object_schema(tp)
    if isinstance(tp, type) and issubclass(tp, enum.IntEnum):
        return {"type": "integer", "oneOf": [{"title": e.name, "const": e.value} for e in tp]}
    return {bool: {"type": "boolean"}, int: {"type": "integer"}, float: {"type": "number"},
            str: {"type": "string"}}.get(tp, {})


def _object_schema(cls) -> JSON:
    hints = _hints(cls)
    fs = fields(cls)
    return {**({"title": cls.TITLE} if hasattr(cls, "TITLE") else {}), "type": "object",
            "properties": {_json_name(f): {**_type_schema(hints[f.name]), **f.metadata.get("schema", {})}
                           for f in fs},
            "required": [_json_name(f) for f in fs if _required(f)]}


def json_schema(cls) -> JSON:
    """The JSON schema of a message type (its title is the type's ``TITLE``)."""
    return _object_schema(cls)


@functools.cache
def _json_fields(cls) -> tuple[tuple[str, str, bool], ...]:
    """(attribute, JSON name, left out while None) of each field: to_json runs per message."""
    return tuple((f.name, _json_name(f), f.default is None) for f in fields(cls))


def to_json(message) -> JSON:
    """A message as plain JSON values."""
    out = {}
    for name, json_name, optional in _json_fields(type(message)):
        value = getattr(message, name)
        if value is None and optional:
            continue
        out[json_name] = _encode(value)
    return out


def json_default(value) -> Any:
    """``json.dumps``'s ``default`` that writes a message as :func:`to_json` would:
    ``json.dumps(message, default=json_default)`` is ``json.dumps(to_json(message), default=jsonable)``
    to the byte, but json's C encoder walks the lists, numbers and strings, and Python runs only
    once per message object (a run log writes several hundred of them per step)."""
    encode = _shallow_encoder(type(value))
    return jsonable(value) if encode is None else encode(value)


@functools.cache
def _shallow_encoder(cls) -> Callable[[Any], JSON] | None:
    """A message type's fields as a dict in :func:`to_json`'s order, leaving out a None that
    defaults to None, their values as they are; built once per type, since the run log calls it
    for every point of every drawn line (attrgetter and zip do the per-field work in C)."""
    if not hasattr(cls, "__dataclass_fields__"):
        return None
    specs = _json_fields(cls)
    names, keys = [name for name, _, _ in specs], tuple(key for _, key, _ in specs)
    omissible = tuple(key for _, key, optional in specs if optional)
    values = operator.attrgetter(*names) if len(names) > 1 else lambda m: (getattr(m, names[0]),) if names else ()

    def encode(message) -> JSON:
        out = dict(zip(keys, values(message)))
        for key in omissible:
            if out[key] is None:
                del out[key]
        return out
    return encode


_PLAIN = (float, int, str, bool, type(None))


def _encode(value):
    kind = type(value)
    if kind in _PLAIN:
        return value
    if hasattr(kind, "__dataclass_fields__"):
        return to_json(value)
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, enum.IntEnum):
        return int(value)
    return value


def from_json(cls, data: Any, source: str = "message"):
    """Inverse of :func:`to_json`; keys the type does not know are ignored. Numpy scalars become
    Python values, so a stage's own record (``Track.record()``, ...) converts the same way."""
    try:
        return _decode(cls, data)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"malformed {getattr(cls, 'TITLE', cls.__name__)} message ({exc})", source=source) from None


def _decode(tp, value):
    return _decoder(tp)(value)


@functools.cache
def _decoder(tp) -> Callable[[Any], Any]:
    """The function that decodes a JSON value into ``tp``, built once per type: a run log decodes
    every step's messages, and the loop builds them from its stages' records the same way. The
    decoders of a type's parts are looked up on its first use (a type may hold itself) and kept:
    the cache's lookup hashes the type, which for ``list[float]`` or ``str | None`` costs more
    than decoding its value."""
    inner = _optional_inner(tp)
    if inner is not None:
        decode_inner = functools.cache(lambda: _decoder(inner))
        return lambda value: None if value is None else decode_inner()(value)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is list:
        items = functools.cache(lambda: _decoder(args[0]))

        def decode_list(value):
            if not isinstance(value, list):
                raise TypeError(f"expected a list, got {type(value).__name__}")
            item = items()
            return [item(v) for v in value]
        return decode_list
    if origin is dict:
        values = functools.cache(lambda: _decoder(args[1]))

        def decode_dict(value):
            if not isinstance(value, dict):
                raise TypeError(f"expected an object, got {type(value).__name__}")
            item = values()
            return {k: item(v) for k, v in value.items()}
        return decode_dict
    if is_dataclass(tp):
        hints = _hints(tp)
        plan = functools.cache(lambda: tuple((f.name, _json_name(f), _decoder(hints[f.name]), _required(f))
                                             for f in fields(tp)))

        def decode_object(value):
            if not isinstance(value, dict):
                raise TypeError(f"expected an object, got {type(value).__name__}")
            kwargs = {}
            for attr, name, decode, required in plan():
                if name in value:
                    kwargs[attr] = decode(value[name])
                elif required:
                    raise KeyError(name)
            return tp(**kwargs)
        return decode_object
    if tp is bool:
        def decode_bool(value):
            if not isinstance(value, (bool, np.bool_)):
                raise TypeError(f"expected true or false, got {value!r}")
            return bool(value)
        return decode_bool
    if isinstance(tp, type) and issubclass(tp, enum.IntEnum):
        return lambda value: tp(_decoder(int)(value))
    if tp in (int, float):
        kind = numbers.Integral if tp is int else numbers.Real

        def decode_number(value):
            if type(value) is tp:
                return value
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, kind):
                raise TypeError(f"expected {'an integer' if tp is int else 'a number'}, got {value!r}")
            return tp(value)
        return decode_number
    if tp is str:
        def decode_str(value):
            if not isinstance(value, str):
                raise TypeError(f"expected a string, got {value!r}")
            return value
        return decode_str
    return lambda value: value


# --------------------------------------------------------------------------------- messages
@dataclass(frozen=True)
class ActorState:
    """An actor's true state at one time, in the planning frame (m, rad, m/s).

    ``key`` marks the scenario's key objects, the ones its summary is about; ``name`` is what
    plots call them. ``box`` (xyxy px) and ``hard`` (the PeSOTIF key flag of its label) are what
    the rendered frame showed of it, when perception ran on a rendered frame.
    """

    ident: int
    cls: str
    x: float
    y: float
    heading: float = 0.0
    speed: float = 0.0
    radius: float = 0.0
    key: bool = False
    name: str = ""
    posture: str | None = None
    look: str | None = None
    box: list[float] | None = None
    hard: bool | None = None


@dataclass
class VehicleState:
    TOPIC: ClassVar[str] = "/vehicle"
    TITLE: ClassVar[str] = "sotif.VehicleState"

    t: float
    u: float
    v: float
    r: float
    phi: float
    X: float
    Y: float

    @classmethod
    def of(cls, t: float, state) -> VehicleState:
        return cls(float(t), *(float(v) for v in state))

    @property
    def state(self) -> np.ndarray:
        return np.array([self.u, self.v, self.r, self.phi, self.X, self.Y])


MANOEUVRE_STATUS = "minimal_risk"   # Plan.status of a step the minimal-risk manoeuvre commanded


@dataclass
class Plan:
    TOPIC: ClassVar[str] = "/plan"
    TITLE: ClassVar[str] = "sotif.Plan"

    status: str
    fallback_reason: str | None
    force: float
    steer: float
    solve_ms: float
    solve_cpu_ms: float
    step_ms: float
    cost: float | None               # None: no optimiser's cost (the minimal-risk manoeuvre plans none)
    cost_terms: dict[str, float]
    constraint_activity: float
    trajectory: list[list[float]]    # the predicted (X, Y), m

    @classmethod
    def of(cls, p: PlanResult) -> Plan:
        # A plan without a cost carries NaN, which JSON cannot spell: a strict reader (a browser's
        # JSON.parse) would refuse the message.
        cost = float(p.cost) if math.isfinite(p.cost) else None
        return cls(p.status, p.fallback_reason, float(p.F_xT), float(p.delta_f), float(p.solve_ms),
                   float(p.solve_cpu_ms), float(p.step_ms), cost,
                   {k: float(v) for k, v in p.cost_terms.items()}, float(p.constraint_activity),
                   rounded(p.predicted_states[:, [IX, IY]], 3))

    @property
    def command(self) -> np.ndarray:
        return np.array([self.force, self.steer])


@dataclass
class Perception:
    TOPIC: ClassVar[str] = "/perception/objects"
    TITLE: ClassVar[str] = "sotif.EnsembleObjects"

    objects: list[dict[str, Any]]   # EnsembleObjects.records()
    class_names: list[str]
    members: int
    lost: bool                      # no usable frame: the tracks coasted


@dataclass
class TrackState:
    """A confirmed track and where ranging places it (road frame)."""

    id: int
    box: list[float]
    class_name: str = field(metadata={"json": "class"})
    confidence: float
    entropy: float                  # the filtered risk score named by ``score`` (E* by default)
    raw_entropy: float              # ... of the last matched object
    level: int
    detected: int
    members: int
    hits: int
    misses: int
    confirmed: bool
    born: float
    x: float
    y: float
    vx: float
    vy: float
    range: float
    lateral: float
    score: str = DEFAULT_SCORE      # absent from logs written before sotif had other scores
    sigma_x: float = 0.0            # standard deviation of x and y, ranging's (m); 0 in older logs
    sigma_y: float = 0.0


@dataclass
class Tracks:
    TOPIC: ClassVar[str] = "/tracks"
    TITLE: ClassVar[str] = "sotif.Tracks"

    tracks: list[TrackState]


@dataclass
class Risk:
    TOPIC: ClassVar[str] = "/risk"
    TITLE: ClassVar[str] = "sotif.Risk"

    inherent: float
    external: float
    overall: float
    terms: dict[str, float]
    # The plan's smallest predicted clearance to an object's 3σ extent, that object's d_req, how
    # far along the plan (s) and which track (sotif.runtime.risk.plan_clearance_risk); null: none.
    min_clearance_m: float | None = None
    required_clearance_m: float | None = None
    clearance_time_s: float | None = None
    clearance_track: int | None = None


@dataclass
class StateChange:
    """A supervisor transition."""

    t: float
    source: str = field(metadata={"json": "from"})
    target: str = field(metadata={"json": "to"})
    reason: str


@dataclass
class SupervisorState:
    TOPIC: ClassVar[str] = "/state"
    TITLE: ClassVar[str] = "sotif.SupervisorState"

    state: str
    target_speed: float
    transition: StateChange | None


@dataclass
class Timings:
    TOPIC: ClassVar[str] = "/timings"
    TITLE: ClassVar[str] = "sotif.StageTimings"

    stages_ms: dict[str, float]
    over_budget: list[str]          # the stages over their budget this step


# Fault kinds (``Event.fault``): what went wrong, whatever the message says.
MEMBER_FAULT = "member"             # with ``member`` and ``detail`` (raised, invalid_output, deadline)
FRAME_LOST = "frame_lost"
PERCEPTION_FAILED = "perception_failed"
PLANNER_FALLBACK = "planner_fallback"
OVER_BUDGET = "over_budget"
INTERFACE = "interface"             # at the vehicle interface (stage "plant"), ``detail`` what: lost, late, ...


@dataclass
class Event:
    """A fault (``kind`` "fault": ``fault``, ``stage``, maybe ``member``/``detail``) or a supervisor
    transition (``kind`` "transition": ``t``, ``from``, ``to``, ``reason``); ``message`` is for people."""

    TOPIC: ClassVar[str] = "/events"
    TITLE: ClassVar[str] = "sotif.Event"

    kind: str
    message: str
    fault: str | None = None
    stage: str | None = None
    member: int | None = None
    detail: str | None = None
    t: float | None = None
    source: str | None = field(default=None, metadata={"json": "from"})
    target: str | None = field(default=None, metadata={"json": "to"})
    reason: str | None = None

    @classmethod
    def of_fault(cls, fault: str, stage: str, message: str, member: int | None = None,
                 detail: str | None = None) -> Event:
        return cls("fault", message, fault=fault, stage=stage, member=member, detail=detail)

    @classmethod
    def of_transition(cls, transition: StateChange) -> Event:
        return cls("transition", transition.reason, t=transition.t, source=transition.source,
                   target=transition.target, reason=transition.reason)


@dataclass
class CanFrame:
    """A CAN frame the controller sent (``tx``) or received (``rx``) in period ``period``: the raw
    frame and, for a frame of the vehicle interface's DBC, its message, decoded signals and whether
    its checksum held (``sotif.sil.dbc.VehicleDbc.record`` makes one)."""

    TOPIC: ClassVar[str] = "/can/frames"
    TITLE: ClassVar[str] = "sotif.CanFrame"

    period: int
    direction: str = field(metadata={"schema": {"enum": ["tx", "rx"]}})
    timestamp: float                # s since the epoch, when it went out or came in
    id: int                         # arbitration id
    extended: bool
    dlc: int
    data: str = field(metadata={"schema": {"contentEncoding": "base16"}})   # the payload, hex
    name: str | None = None         # its DBC message; None for other traffic
    signals: dict[str, float] = field(default_factory=dict)
    checksum_ok: bool | None = None


@dataclass
class Truth:
    TOPIC: ClassVar[str] = "/truth"
    TITLE: ClassVar[str] = "sotif.GroundTruth"

    actors: list[ActorState]


@dataclass
class Timestamp:
    """A point in time (Foxglove's ``time``)."""

    TITLE: ClassVar[str] = "time"

    sec: int = field(metadata={"schema": {"minimum": 0}})
    nsec: int = field(metadata={"schema": {"minimum": 0, "maximum": 999_999_999}})

    @classmethod
    def of(cls, t: float) -> Timestamp:
        """``t`` seconds (≥ 0, the log's clock) as whole seconds and nanoseconds."""
        nanoseconds = int(round(t * 1e9))
        return cls(nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000)


@dataclass
class CompressedImage:
    """foxglove.CompressedImage, so Foxglove shows the camera."""

    TOPIC: ClassVar[str] = "/camera/image"
    TITLE: ClassVar[str] = "foxglove.CompressedImage"

    timestamp: Timestamp
    frame_id: str
    format: str
    data: str = field(metadata={"schema": {"contentEncoding": "base64"}})

    def __post_init__(self) -> None:
        # A log's image that is not base64 is a malformed message, not a crash of whoever draws it.
        try:
            base64.b64decode(self.data, validate=True)
        except (binascii.Error, TypeError):
            raise ValueError("image data is not base64") from None

    @classmethod
    def from_jpeg(cls, data: bytes, t: float, frame_id: str = "camera") -> CompressedImage:
        # Base64 by construction: __post_init__'s check (decoding the frame again) is for a log's text.
        image = object.__new__(cls)
        image.timestamp, image.frame_id, image.format = Timestamp.of(t), frame_id, "jpeg"
        image.data = base64.b64encode(data).decode("ascii")
        return image

    @property
    def jpeg(self) -> bytes:
        return base64.b64decode(self.data)


@dataclass
class RunInfo:
    """What a run was: written once, before its first step."""

    TOPIC: ClassVar[str] = "/run"
    TITLE: ClassVar[str] = "sotif.RunInfo"

    planner: str
    solver: str
    dt: float
    scenario: str | None             # registered name; None for recorded frames
    params: dict[str, Any] | None    # the scenario's parameters
    source: str | None = None        # recorded frames instead of the synthetic world
    thresholds: list[float] = field(default_factory=list)
    members: list[str] = field(default_factory=list)
    class_names: list[str] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)   # injected
    config: dict[str, Any] | None = None   # the run's whole configuration, to reproduce it from the log
    case: int | None = None          # the scenario's scripted case whose perception stream it ran on


@dataclass(kw_only=True)
class Step:
    """One planning step at time ``t``: the state then, and what each stage made of it. The field
    order is the order a log writes them: the plan and the vehicle state come late, so a step cut
    short by a kill lacks them and is dropped as a whole."""

    t: float
    image: CompressedImage | None = None
    perception: Perception | None = None
    tracks: Tracks | None = None
    risk: Risk | None = None
    state: SupervisorState | None = None
    plan: Plan
    vehicle: VehicleState
    timings: Timings | None = None
    truth: Truth | None = None
    events: list[Event] = field(default_factory=list)

    @property
    def faults(self) -> list[Event]:
        return [e for e in self.events if e.kind == "fault"]

    @property
    def transitions(self) -> list[Event]:
        return [e for e in self.events if e.kind == "transition"]


def _step_messages() -> dict[str, tuple[type, bool]]:
    out = {}
    for f in fields(Step):
        tp = _hints(Step)[f.name]
        tp = _optional_inner(tp) or tp
        if typing.get_origin(tp) is list:
            out[f.name] = (typing.get_args(tp)[0], True)
        elif is_dataclass(tp):
            out[f.name] = (tp, False)
    return out


# The Step fields that hold messages, in log order: field name -> (message type, a list of them?).
STEP_MESSAGES: dict[str, tuple[type, bool]] = _step_messages()
MESSAGE_TYPES: tuple[type, ...] = (RunInfo, *(tp for tp, _ in STEP_MESSAGES.values()))   # every run's
# Only a run whose plant is reached over CAN has these: a stream beside the steps, not a stage's output.
INTERFACE_TYPES: tuple[type, ...] = (CanFrame,)


@dataclass
class RunRecord:
    """One run (a planner's closed loop): its info and its steps in order; ``final_state`` is the
    state after the last step's command where it is known (a log keeps the states planned from);
    ``can_frames`` every frame on the vehicle interface, in order, where the plant is reached over CAN."""

    name: str
    info: RunInfo
    steps: list[Step] = field(default_factory=list)
    final_state: np.ndarray | None = None
    can_frames: list[CanFrame] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def t(self) -> np.ndarray:
        return np.array([s.t for s in self.steps])

    @property
    def states(self) -> np.ndarray:
        return np.array([s.vehicle.state for s in self.steps]).reshape(-1, NX)

    @property
    def last_state(self) -> np.ndarray:
        return self.final_state if self.final_state is not None else self.states[-1]

    @property
    def commands(self) -> np.ndarray:
        return np.array([s.plan.command for s in self.steps]).reshape(-1, 2)

    def plan_values(self, name: str, planned_only: bool = False) -> np.ndarray:
        """A numeric field of every step's plan (``solve_ms``, ``step_ms``, ...); ``planned_only``:
        of the steps the planner planned, not those the minimal-risk manoeuvre commanded (which
        solve nothing: their times are 0)."""
        return np.array([getattr(s.plan, name) for s in self.steps
                         if not planned_only or s.plan.status != MANOEUVRE_STATUS], dtype=float)

    @property
    def fallback_steps(self) -> int:
        return sum(s.plan.status == "fallback" for s in self.steps)   # not the minimal-risk manoeuvre's

    @property
    def has_perception(self) -> bool:
        return any(s.tracks is not None for s in self.steps)


def max_lateral_deviation(a: RunRecord, b: RunRecord) -> float:
    """Largest lateral distance between two runs on the same time grid."""
    n = min(len(a), len(b))
    return float(np.abs(a.states[:n, IY] - b.states[:n, IY]).max())

"""What Foxglove draws of a run: its well-known message types, made from each logged step.

A run log keeps the typed messages of :mod:`sotif.scenario.record` (the camera frame among them,
already a ``foxglove.CompressedImage``); beside them :class:`~sotif.runtime.log.RunLog` writes what
:func:`view_messages` makes of every step, on the run's topics:

- ``/camera/annotations`` (``foxglove.ImageAnnotations``): each ensemble object drawn on the frame
  as in Fig. 10 — the mean box and the two dashed 3σ boxes coloured by level (white, yellow, red),
  and the object's info lines (:func:`sotif.perception.render.info_lines`, the annotated video's);
- ``/scene`` (``foxglove.SceneUpdate``, frame ``map`` = the road frame): the road, its lane lines
  and shoulder, the ego vehicle (in its own frame), every track with its ±2σ position spread, the
  potential-field footprint its planner gives it (eqs 8-11), the d_req band PUADM keeps clear of
  (:func:`sotif.planning.clearance.required_clearance`) and the MPC's planned path;
- ``/tf`` (``foxglove.FrameTransform``): ``map`` → ``RUN/ego``, the ego pose;
- ``/log`` (``foxglove.Log``): supervisor transitions and faults.

The message types are dataclasses of Foxglove's published schemas (docs.foxglove.dev, message
schemas: field names, types and enums), so their JSON schemas come from the same derivation as our
own (:func:`sotif.scenario.record.json_schema`); a log reader validates either kind alike. Writing
them ourselves instead of depending on ``foxglove-sdk`` keeps a 19 MB native wheel out of the
install for about a hundred lines of plain data definitions.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from sotif.perception.render import LEVEL_COLOURS_BGR, info_lines
from sotif.planning.clearance import VULNERABLE_CLASSES, required_clearance
from sotif.planning.field import FieldConfig, Road, field_size
from sotif.planning.vehicle import VehicleParams
from sotif.quantify.types import LEVEL_NAMES, PESOTIF_CLASSES, EnsembleObjects, three_sigma_boxes
from sotif.scenario.record import CompressedImage, Event, Perception, RunInfo, Step, Timestamp, TrackState

MAP_FRAME = "map"


# --------------------------------------------------------------- Foxglove's message schemas
class LineType(enum.IntEnum):
    LINE_STRIP = 0
    LINE_LOOP = 1
    LINE_LIST = 2


class PointsAnnotationType(enum.IntEnum):
    UNKNOWN = 0
    POINTS = 1
    LINE_LOOP = 2
    LINE_STRIP = 3
    LINE_LIST = 4


class SceneEntityDeletionType(enum.IntEnum):
    MATCHING_ID = 0
    ALL = 1


class LogLevel(enum.IntEnum):
    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


@dataclass
class Duration:
    TITLE: ClassVar[str] = "duration"

    sec: int = 0
    nsec: int = field(default=0, metadata={"schema": {"minimum": 0, "maximum": 999_999_999}})


@dataclass
class Color:
    TITLE: ClassVar[str] = "foxglove.Color"

    r: float
    g: float
    b: float
    a: float = 1.0


@dataclass
class Vector3:
    TITLE: ClassVar[str] = "foxglove.Vector3"

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass
class Point3:
    TITLE: ClassVar[str] = "foxglove.Point3"

    x: float
    y: float
    z: float = 0.0


@dataclass
class Point2:
    TITLE: ClassVar[str] = "foxglove.Point2"

    x: float
    y: float


@dataclass
class Quaternion:
    TITLE: ClassVar[str] = "foxglove.Quaternion"

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0

    @classmethod
    def yaw(cls, angle: float) -> Quaternion:
        return cls(0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


@dataclass
class Pose:
    TITLE: ClassVar[str] = "foxglove.Pose"

    position: Vector3 = field(default_factory=Vector3)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class KeyValuePair:
    TITLE: ClassVar[str] = "foxglove.KeyValuePair"

    key: str
    value: str


@dataclass
class ArrowPrimitive:
    TITLE: ClassVar[str] = "foxglove.ArrowPrimitive"

    pose: Pose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: Color


@dataclass
class CubePrimitive:
    TITLE: ClassVar[str] = "foxglove.CubePrimitive"

    pose: Pose
    size: Vector3
    color: Color


@dataclass
class SpherePrimitive:
    TITLE: ClassVar[str] = "foxglove.SpherePrimitive"

    pose: Pose
    size: Vector3
    color: Color


@dataclass
class CylinderPrimitive:
    TITLE: ClassVar[str] = "foxglove.CylinderPrimitive"

    pose: Pose
    size: Vector3
    bottom_scale: float
    top_scale: float
    color: Color


@dataclass
class LinePrimitive:
    TITLE: ClassVar[str] = "foxglove.LinePrimitive"

    type: LineType
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3]
    color: Color
    colors: list[Color] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)


@dataclass
class TriangleListPrimitive:
    TITLE: ClassVar[str] = "foxglove.TriangleListPrimitive"

    pose: Pose
    points: list[Point3]
    color: Color
    colors: list[Color] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)


@dataclass
class TextPrimitive:
    TITLE: ClassVar[str] = "foxglove.TextPrimitive"

    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


@dataclass
class ModelPrimitive:
    TITLE: ClassVar[str] = "foxglove.ModelPrimitive"

    pose: Pose
    scale: Vector3
    color: Color
    override_color: bool
    url: str
    media_type: str
    data: str = field(metadata={"schema": {"contentEncoding": "base64"}})


@dataclass
class SceneEntity:
    TITLE: ClassVar[str] = "foxglove.SceneEntity"

    timestamp: Timestamp
    frame_id: str
    id: str
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: bool = False
    metadata: list[KeyValuePair] = field(default_factory=list)
    arrows: list[ArrowPrimitive] = field(default_factory=list)
    cubes: list[CubePrimitive] = field(default_factory=list)
    spheres: list[SpherePrimitive] = field(default_factory=list)
    cylinders: list[CylinderPrimitive] = field(default_factory=list)
    lines: list[LinePrimitive] = field(default_factory=list)
    triangles: list[TriangleListPrimitive] = field(default_factory=list)
    texts: list[TextPrimitive] = field(default_factory=list)
    models: list[ModelPrimitive] = field(default_factory=list)


@dataclass
class SceneEntityDeletion:
    TITLE: ClassVar[str] = "foxglove.SceneEntityDeletion"

    timestamp: Timestamp
    type: SceneEntityDeletionType
    id: str = ""


@dataclass
class SceneUpdate:
    TOPIC: ClassVar[str] = "/scene"
    TITLE: ClassVar[str] = "foxglove.SceneUpdate"

    deletions: list[SceneEntityDeletion]
    entities: list[SceneEntity]


@dataclass
class FrameTransform:
    TOPIC: ClassVar[str] = "/tf"
    TITLE: ClassVar[str] = "foxglove.FrameTransform"

    timestamp: Timestamp
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


@dataclass
class CircleAnnotation:
    TITLE: ClassVar[str] = "foxglove.CircleAnnotation"

    timestamp: Timestamp
    position: Point2
    diameter: float
    thickness: float
    fill_color: Color
    outline_color: Color


@dataclass
class PointsAnnotation:
    TITLE: ClassVar[str] = "foxglove.PointsAnnotation"

    timestamp: Timestamp
    type: PointsAnnotationType
    points: list[Point2]
    outline_color: Color
    thickness: float
    outline_colors: list[Color] = field(default_factory=list)
    fill_color: Color = field(default_factory=lambda: Color(0.0, 0.0, 0.0, 0.0))


@dataclass
class TextAnnotation:
    TITLE: ClassVar[str] = "foxglove.TextAnnotation"

    timestamp: Timestamp
    position: Point2
    text: str
    font_size: float
    text_color: Color
    background_color: Color


@dataclass
class ImageAnnotations:
    TOPIC: ClassVar[str] = "/camera/annotations"
    TITLE: ClassVar[str] = "foxglove.ImageAnnotations"

    circles: list[CircleAnnotation]
    points: list[PointsAnnotation]
    texts: list[TextAnnotation]


@dataclass
class Log:
    TOPIC: ClassVar[str] = "/log"
    TITLE: ClassVar[str] = "foxglove.Log"

    timestamp: Timestamp
    level: LogLevel
    message: str
    name: str
    file: str = ""
    line: int = field(default=0, metadata={"schema": {"minimum": 0}})


# The Foxglove types a run log writes on a run's topics besides the camera frame (a step message).
VIEW_TYPES: tuple[type, ...] = (ImageAnnotations, SceneUpdate, FrameTransform, Log)
WELL_KNOWN_TYPES: tuple[type, ...] = (CompressedImage, *VIEW_TYPES)


# ------------------------------------------------------------------------------ the views
@dataclass(frozen=True)
class SceneSetup:
    """What a run's scene needs beyond its steps: the run's name (its frames' prefix), its road,
    whether its planner's fields are uncertainty-aware (PUADM) and the ego body."""

    run: str
    road: Road = Road()
    uncertainty_aware: bool = True
    vehicle: VehicleParams = VehicleParams()
    fields: FieldConfig = FieldConfig()

    @classmethod
    def of(cls, run: str, info: RunInfo) -> SceneSetup:
        from sotif.scenario.registry import build_scenario

        road = Road() if info.scenario is None else build_scenario(info.scenario, info.params or {},
                                                                   source=f"run {run} info").road
        return cls(run, road, info.planner == "puadm")

    @property
    def ego_frame(self) -> str:
        return f"{self.run}/ego"


LEVEL_COLOURS = tuple(Color(round(r / 255, 3), round(g / 255, 3), round(b / 255, 3))   # Fig. 10's, as RGB
                      for b, g, r in LEVEL_COLOURS_BGR)
_CLEAR = Color(0.0, 0.0, 0.0, 0.0)
_LABEL_BACKGROUND = Color(0.0, 0.0, 0.0, 0.7)
_FONT_PX = 10.0
_DASH_PX = 6.0
_AHEAD_M, _BEHIND_M = 120.0, 30.0      # how much road the scene draws around the ego vehicle
_LANE_DASH_M, _LANE_GAP_M = 3.0, 6.0
# Body (length, width, height) drawn for a track, m: a person-sized post for the vulnerable classes.
_VULNERABLE_BODY = (0.6, 0.6, 1.8)
_VEHICLE_BODY = (4.5, 1.8, 1.5)
_SMALL_BODY = (0.4, 0.4, 0.8)
_VEHICLES = ("car", "bus", "truck", "train")


def _box_points(box: Sequence[float]) -> list[Point2]:
    x1, y1, x2, y2 = (round(float(v), 1) for v in box)
    return [Point2(x1, y1), Point2(x2, y1), Point2(x2, y2), Point2(x1, y2)]


def dashed_box(box: Sequence[float], dash: float = _DASH_PX) -> list[Point2]:
    """The box's outline as LINE_LIST dashes of ``dash`` px with equal gaps (Fig. 10's 3σ boxes)."""
    corners = _box_points(box)
    out = []
    for a, b in zip(corners, corners[1:] + corners[:1]):
        length = math.hypot(b.x - a.x, b.y - a.y)
        for k in range(math.ceil(length / (2 * dash))):
            for s in (2 * dash * k, min(2 * dash * k + dash, length)):
                f = s / length
                out.append(Point2(round(a.x + (b.x - a.x) * f, 1), round(a.y + (b.y - a.y) * f, 1)))
    return out


def image_annotations(perception: Perception, t: float) -> ImageAnnotations:
    """Fig. 10 on the camera frame: each object's box, its dashed 3σ boxes and its info lines,
    coloured by level; the most uncertain drawn last, as in the annotated video."""
    objects = EnsembleObjects.from_records(perception.objects, perception.members, perception.class_names,
                                           num_classes=len(perception.class_names))
    stamp = Timestamp.of(t)
    inner, outer = three_sigma_boxes(objects.boxes, objects.box_std)
    points, texts = [], []
    for i in np.argsort(objects.penalized_entropy, kind="stable"):
        colour = LEVEL_COLOURS[int(objects.level[i])]
        box = [float(v) for v in objects.boxes[i]]
        points.append(PointsAnnotation(stamp, PointsAnnotationType.LINE_LOOP, _box_points(box), colour, 2.0))
        for sigma_box in (outer[i], inner[i]):
            points.append(PointsAnnotation(stamp, PointsAnnotationType.LINE_LIST, dashed_box(sigma_box), colour, 1.0))
        lines = info_lines(objects, int(i))
        x1, y1, _, y2 = (round(v, 1) for v in box)
        top = y1 - (_FONT_PX + 2) * len(lines)
        top = top if top >= 0 else y2 + 2
        for k, text in enumerate(lines):
            texts.append(TextAnnotation(stamp, Point2(x1, top + (_FONT_PX + 2) * (k + 1)), text, _FONT_PX, colour,
                                        _LABEL_BACKGROUND))
    return ImageAnnotations([], points, texts)


def _body(class_name: str) -> tuple[float, float, float]:
    if class_name in VULNERABLE_CLASSES:
        return _VULNERABLE_BODY
    return _VEHICLE_BODY if class_name in _VEHICLES else _SMALL_BODY


def _line(kind: LineType, xy: Sequence[tuple[float, float]], colour: Color, thickness: float) -> LinePrimitive:
    return LinePrimitive(kind, Pose(), thickness, False, [Point3(round(x, 3), round(y, 3)) for x, y in xy], colour)


def _ellipse(x: float, y: float, half_length: float, half_width: float, n: int = 16) -> list[tuple[float, float]]:
    return [(x + half_length * c, y + half_width * s) for c, s in _unit_circle(n)]


@functools.cache
def _unit_circle(n: int) -> tuple[tuple[float, float], ...]:
    return tuple((math.cos(a), math.sin(a)) for a in (2 * math.pi * k / n for k in range(n)))


def _rectangle(x: float, y: float, half_length: float, half_width: float) -> list[tuple[float, float]]:
    return [(x - half_length, y - half_width), (x + half_length, y - half_width),
            (x + half_length, y + half_width), (x - half_length, y + half_width)]


def _text(x: float, y: float, z: float, text: str, colour: Color) -> TextPrimitive:
    return TextPrimitive(Pose(Vector3(round(x, 3), round(y, 3), z)), True, 14.0, True, colour, text)


def _road(setup: SceneSetup, t: float, ego_x: float) -> SceneEntity:
    road = setup.road
    x0, x1 = float(ego_x) - _BEHIND_M, float(ego_x) + _AHEAD_M
    surface = [(x0, road.right_edge), (x1, road.right_edge), (x1, road.left_edge),
               (x0, road.right_edge), (x1, road.left_edge), (x0, road.left_edge)]
    white = Color(1.0, 1.0, 1.0)
    lines = [_line(LineType.LINE_STRIP, [(x0, y), (x1, y)], white, 0.15) for y in (road.right_edge, road.left_edge)]
    if road.shoulder > 0:   # the ego lane's right line, between the lane and its shoulder
        lines.append(_line(LineType.LINE_STRIP, [(x0, road.lane_line(0)), (x1, road.lane_line(0))], white, 0.12))
    period = _LANE_DASH_M + _LANE_GAP_M
    first = math.floor(x0 / period)   # dashes fixed on the road, not moving with the ego vehicle
    dashes = [(x, road.lane_line(i)) for i in range(1, road.lanes)
              for k in range(first, math.ceil(x1 / period)) for x in (k * period, k * period + _LANE_DASH_M)]
    if dashes:
        lines.append(_line(LineType.LINE_LIST, dashes, white, 0.12))
    grey = Color(0.25, 0.25, 0.27)
    return SceneEntity(Timestamp.of(t), MAP_FRAME, "road", lines=lines, triangles=[
        TriangleListPrimitive(Pose(Vector3(z=-0.02)), [Point3(round(x, 3), round(y, 3)) for x, y in surface], grey)])


def _ego(setup: SceneSetup, step: Step) -> SceneEntity:
    v = setup.vehicle
    state = step.state.state if step.state is not None else "-"
    return SceneEntity(
        Timestamp.of(step.t), setup.ego_frame, "ego", frame_locked=True,
        cubes=[CubePrimitive(Pose(Vector3(z=0.75)), Vector3(v.length, v.width, 1.5), Color(0.12, 0.47, 0.71))],
        texts=[_text(0.0, 0.0, 2.2, f"{setup.run} {step.vehicle.u:.1f} m/s {state}", Color(1.0, 1.0, 1.0))])


def _track(setup: SceneSetup, track: TrackState, t: float) -> SceneEntity:
    colour = LEVEL_COLOURS[track.level]
    length, width, height = _body(track.class_name)
    # The planner plans a class it has no field for as a person (sotif.runtime.loop): so does the scene.
    planned_as = track.class_name if track.class_name in PESOTIF_CLASSES else "person"
    lam_x, lam_y = field_size(planned_as, track.level, setup.uncertainty_aware, setup.fields)
    d_req = required_clearance(planned_as, track.level, track.sigma_y)
    band = width / 2 + d_req + setup.vehicle.width / 2    # where the ego's centre line must not come
    heading = math.atan2(track.vy, track.vx) if (track.vx or track.vy) else 0.0
    spread = _ellipse(track.x, track.y, max(2 * track.sigma_x, 0.05), max(2 * track.sigma_y, 0.05))
    lines = [
        _line(LineType.LINE_LOOP, spread, colour, 0.06),
        _line(LineType.LINE_LOOP, _ellipse(track.x, track.y, lam_x, lam_y), Color(colour.r, colour.g, colour.b, 0.5),
              0.05),
        _line(LineType.LINE_LOOP, _rectangle(track.x, track.y, (length + setup.vehicle.length) / 2, band),
              Color(1.0, 0.5, 0.05, 0.9), 0.08),
    ]
    label = (f"#{track.id} {track.class_name} {track.score} {track.entropy:.2f} {LEVEL_NAMES[track.level]}\n"
             f"d_req {d_req:.2f} m")
    return SceneEntity(
        Timestamp.of(t), MAP_FRAME, f"track/{track.id}", lines=lines,
        metadata=[KeyValuePair("class", track.class_name), KeyValuePair("level", LEVEL_NAMES[track.level]),
                  KeyValuePair("d_req_m", f"{d_req:.3f}")],
        cubes=[CubePrimitive(Pose(Vector3(round(track.x, 3), round(track.y, 3), height / 2), Quaternion.yaw(heading)),
                             Vector3(length, width, height), colour)],
        texts=[_text(track.x, track.y, height + 0.6, label, colour)])


def _plan(step: Step) -> SceneEntity:
    return SceneEntity(Timestamp.of(step.t), MAP_FRAME, "plan", lines=[
        _line(LineType.LINE_STRIP, [tuple(p) for p in step.plan.trajectory], Color(0.2, 0.9, 0.3), 0.12)])


def scene_update(setup: SceneSetup, step: Step) -> SceneUpdate:
    """The top view of one step in the ``map`` frame; it replaces the previous step's entities."""
    entities = [_road(setup, step.t, step.vehicle.X), _ego(setup, step), _plan(step)]
    entities += [_track(setup, track, step.t) for track in (step.tracks.tracks if step.tracks else [])]
    return SceneUpdate([SceneEntityDeletion(Timestamp.of(step.t), SceneEntityDeletionType.ALL)], entities)


def ego_transform(setup: SceneSetup, step: Step) -> FrameTransform:
    v = step.vehicle
    return FrameTransform(Timestamp.of(step.t), MAP_FRAME, setup.ego_frame, Vector3(v.X, v.Y), Quaternion.yaw(v.phi))


def log_entry(setup: SceneSetup, event: Event, t: float) -> Log:
    """A transition is INFO back to nominal and WARNING away from it; a fault is an ERROR."""
    if event.kind == "transition":
        level = LogLevel.INFO if event.target == "nominal" else LogLevel.WARNING
        text = f"{event.source} -> {event.target}: {event.reason}"
        name = f"{setup.run}/supervisor"
    else:
        level, text, name = LogLevel.ERROR, event.message, f"{setup.run}/{event.stage or 'loop'}"
    return Log(Timestamp.of(t), level, text, name)


def view_messages(setup: SceneSetup, step: Step) -> list[tuple[str, Any]]:
    """(topic within the run, message) of every Foxglove view of ``step``."""
    out: list[tuple[str, Any]] = []
    if step.image is not None and step.perception is not None:
        out.append((ImageAnnotations.TOPIC, image_annotations(step.perception, step.t)))
    out.append((FrameTransform.TOPIC, ego_transform(setup, step)))
    out.append((SceneUpdate.TOPIC, scene_update(setup, step)))
    out += [(Log.TOPIC, log_entry(setup, event, step.t)) for event in step.events]
    return out


# ------------------------------------------------------------------------------- the layout
LAYOUT_NAME = "foxglove_layout.json"
_TEMPLATE_RUN = "puadm"


def layout(runs: Sequence[str]) -> dict[str, Any]:
    """The shipped Foxglove layout (``sotif/assets/foxglove/layout.json``, drawn for a run named
    ``puadm``) for a log's ``runs``: the camera with its annotations, the top view following the
    first run's ego vehicle, its risk terms and the worker's E* over time, its supervisor states
    and log; every further run's scene joins the top view and its overall risk the risk plot."""
    import json
    from importlib.resources import files

    template = json.loads(files("sotif").joinpath("assets/foxglove/layout.json").read_text(encoding="utf-8"))
    first, *others = runs

    def rename(value: Any) -> Any:
        if isinstance(value, dict):
            return {rename(k): rename(v) for k, v in value.items()}
        if isinstance(value, list):
            return [rename(v) for v in value]
        if isinstance(value, str):   # a topic, a frame or a label of the template's run
            for old, new in ((f"/{_TEMPLATE_RUN}/", f"/{first}/"), (f"{_TEMPLATE_RUN}/", f"{first}/"),
                             (f"{_TEMPLATE_RUN} ", f"{first} ")):
                if value.startswith(old):
                    return new + value[len(old):]
        return value

    out = rename(template)
    panels = out["configById"]
    for run in others:
        panels["3D!sotif-top-view"]["topics"][f"/{run}{SceneUpdate.TOPIC}"] = {"visible": True}
        panels["Plot!sotif-risk"]["paths"].append({"value": f"/{run}/risk.overall", "enabled": True,
                                                   "timestampMethod": "receiveTime", "label": f"{run} overall"})
    return out

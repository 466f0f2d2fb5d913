"""What Foxglove draws of a run: its well-known message types, made from each logged step.

A run log keeps the typed messages of :mod:`sotif.scenario.record` (the camera frame among them,
already a ``foxglove.CompressedImage``); beside them :class:`~sotif.runtime.log.RunLog` writes what
a run's :class:`RunViews` makes of every step, on the run's topics:

- ``/camera/annotations`` (``foxglove.ImageAnnotations``): each ensemble object drawn on the frame
  as in Fig. 10 — the mean box and the two dashed 3σ boxes coloured by level (white, yellow, red),
  and the object's info lines (:func:`sotif.perception.render.info_lines`, the annotated video's);
- ``/scene`` (``foxglove.SceneUpdate``, frame ``map`` = the road frame): the ego vehicle (in its
  own frame), every track with its ±2σ position spread, the potential-field footprint its planner
  gives it (eqs 8-11), the d_req band PUADM keeps clear of
  (:func:`sotif.planning.clearance.required_clearance`) and the MPC's planned path;
- ``/scene/road`` (``foxglove.SceneUpdate``): the road, its lane lines and shoulder, for the
  stretch of road the ego vehicle is on; written at a run's first step and again only when the ego
  vehicle reaches the next stretch (every 300 m), since the road does not change;
- ``/tf`` (``foxglove.FrameTransform``): ``map`` → ``RUN/ego``, the ego pose;
- ``/log`` (``foxglove.Log``): supervisor transitions and faults.

The message types are dataclasses of Foxglove's published schemas (docs.foxglove.dev, message
schemas: field names, types and enums), so their JSON schemas come from the same derivation as our
own (:func:`sotif.scenario.record.json_schema`); a log reader validates either kind alike. Writing
them ourselves instead of depending on ``foxglove-sdk`` keeps a 19 MB native wheel out of the
install for about a hundred lines of plain data definitions. The annotations, the scene and the
road are built directly as their JSON (plain dicts in those dataclasses' shape), the log thread's
cost being per point drawn.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from sotif.perception.render import LEVEL_COLOURS_BGR, info_lines
from sotif.planning.clearance import VULNERABLE_CLASSES, ClearanceConfig, required_clearance
from sotif.planning.field import FieldConfig, Road, field_size
from sotif.planning.vehicle import VehicleParams
from sotif.quantify.types import LEVEL_NAMES, PESOTIF_CLASSES, EnsembleObjects, three_sigma_boxes
from sotif.scenario.record import (
    CompressedImage,
    Event,
    Perception,
    RunInfo,
    Step,
    Timestamp,
    TrackState,
    to_json,
)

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
# The road is a scene of its own: Foxglove keeps a scene's entities per topic, so the step's
# SceneUpdate (which deletes all of its topic's) leaves it standing, and a seek finds it as the
# topic's latest message.
ROAD_TOPIC = "/scene/road"
VIEW_TOPICS: dict[str, type] = {**{tp.TOPIC: tp for tp in VIEW_TYPES}, ROAD_TOPIC: SceneUpdate}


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
    def of(cls, run: str, info: RunInfo, road: Road) -> SceneSetup:
        """The scene of the run ``info`` describes, on ``road`` (:func:`scenario_road`)."""
        return cls(run, road, info.planner == "puadm")

    @property
    def ego_frame(self) -> str:
        return f"{self.run}/ego"


def scenario_road(run: str, info: RunInfo) -> Road:
    """The road of the scenario the run ``info`` describes (the default road without one)."""
    from sotif.scenario.registry import build_scenario

    if info.scenario is None:
        return Road()
    return build_scenario(info.scenario, info.params or {}, source=f"run {run} info").road


LEVEL_COLOURS = tuple(Color(round(r / 255, 3), round(g / 255, 3), round(b / 255, 3))   # Fig. 10's, as RGB
                      for b, g, r in LEVEL_COLOURS_BGR)
_FONT_PX = 10.0
_DASH_PX = 6.0
_AHEAD_M, _BEHIND_M = 120.0, 30.0      # how much road the top view shows around the ego vehicle at least
_ROAD_STRETCH_M = 300.0                # the road is drawn anew each time the ego vehicle has driven this far
_LANE_DASH_M, _LANE_GAP_M = 3.0, 6.0
# Body (length, width, height) drawn for a track, m: a person-sized post for the vulnerable classes.
_VULNERABLE_BODY = (0.6, 0.6, 1.8)
_VEHICLE_BODY = (4.5, 1.8, 1.5)
_SMALL_BODY = (0.4, 0.4, 0.8)
_VEHICLES = ("car", "bus", "truck", "train")
_ELLIPSE_POINTS = 16
_CLEARANCE = ClearanceConfig()   # the planner's (its defaults), checked once, not per track

# The two high-volume views (the annotations, the scene: hundreds of points a step) are built as
# their JSON, plain dicts shaped by the dataclasses above, whose parts that never change are made
# once here: a Point2/Point3 object per point and json_default's call for each would cost several
# times the encoding itself on the log's thread. Defaults are tuples so that no message can change
# another's by appending to a shared list.
_WIRE = {kind: {k: tuple(v) if isinstance(v, list) else v for k, v in to_json(message).items()}
         for kind, message in (("entity", SceneEntity(Timestamp(0, 0), MAP_FRAME, "")),
                               ("line", LinePrimitive(LineType.LINE_STRIP, Pose(), 0.0, False, [], Color(0, 0, 0))),
                               ("triangles", TriangleListPrimitive(Pose(), [], Color(0, 0, 0))),
                               ("points", PointsAnnotation(Timestamp(0, 0), PointsAnnotationType.UNKNOWN, [],
                                                           Color(0, 0, 0), 0.0)))}
_NO_ROTATION = to_json(Quaternion())
_WHITE = to_json(Color(1.0, 1.0, 1.0))
_LEVEL_WIRE = tuple(to_json(c) for c in LEVEL_COLOURS)
_LABEL_BACKGROUND = to_json(Color(0.0, 0.0, 0.0, 0.7))
_EGO_BLUE = to_json(Color(0.12, 0.47, 0.71))
_BAND_ORANGE = to_json(Color(1.0, 0.5, 0.05, 0.9))
_PLAN_GREEN = to_json(Color(0.2, 0.9, 0.3))
_ROAD_GREY = to_json(Color(0.25, 0.25, 0.27))
# A track's three outlines about its position, per unit half-size: the ±2σ spread and the field
# footprint (ellipses), the d_req band (a rectangle); scaled per track by one array product.
_CIRCLE = np.stack([np.cos(np.arange(_ELLIPSE_POINTS) * 2 * np.pi / _ELLIPSE_POINTS),
                    np.sin(np.arange(_ELLIPSE_POINTS) * 2 * np.pi / _ELLIPSE_POINTS)], axis=1)
_OUTLINES = np.vstack([_CIRCLE, _CIRCLE, [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]])
_OUTLINE_SIZES = (_ELLIPSE_POINTS, _ELLIPSE_POINTS, 4)
_OUTLINE_BOUNDS = tuple(zip(np.cumsum((0, *_OUTLINE_SIZES[:-1])).tolist(), np.cumsum(_OUTLINE_SIZES).tolist()))


def _stamp(t: float) -> dict[str, int]:
    stamp = Timestamp.of(t)
    return {"sec": stamp.sec, "nsec": stamp.nsec}


def _points2(xy: Iterable[Sequence[float]]) -> list[dict[str, float]]:
    return [{"x": x, "y": y} for x, y in xy]


def _points3(xy: Iterable[Sequence[float]]) -> list[dict[str, float]]:
    return [{"x": x, "y": y, "z": 0.0} for x, y in xy]


_CORNERS = [0, 1, 2, 1, 2, 3, 0, 3]   # x1 y1 x2 y2 → (x1, y1), (x2, y1), (x2, y2), (x1, y2)


def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """(n, 4) boxes x1 y1 x2 y2 → (n, 4, 2) corners to 0.1 px, clockwise from the top left."""
    return np.round(np.asarray(boxes, dtype=np.float64).reshape(-1, 4), 1)[:, _CORNERS].reshape(-1, 4, 2)


def dashed_boxes(boxes: np.ndarray, dash: float = _DASH_PX) -> list[list[dict[str, float]]]:
    """Each box's outline as LINE_LIST dashes of ``dash`` px with equal gaps (Fig. 10's 3σ boxes):
    per box, the dashes' end points to 0.1 px as Point2 JSON, every box of a step in one array pass
    (a step draws a few hundred dashes: no [x, y] list is made per point on the way)."""
    corners = _box_corners(boxes)
    start = corners.reshape(-1, 2)                                    # each edge's first corner
    edge = corners[:, [1, 2, 3, 0]].reshape(-1, 2) - start
    length = np.hypot(edge[:, 0], edge[:, 1])
    count = np.ceil(length / (2 * dash)).astype(np.int64)             # dashes per edge
    which = np.repeat(np.arange(len(length)), count)                  # each dash's edge
    last = np.cumsum(count)
    k = np.arange(len(which)) - np.repeat(last - count, count)
    along = length[which]
    s = np.stack([2 * dash * k, np.minimum(2 * dash * k + dash, along)], axis=-1) / along[:, None]   # of the edge
    ends = np.round(start[which, None, :] + edge[which, None, :] * s[..., None], 1)
    xs, ys = ends[..., 0].ravel().tolist(), ends[..., 1].ravel().tolist()
    bounds = [0, *(2 * last[3::4]).tolist()]                          # two end points per dash, four edges per box
    return [_points2(zip(xs[a:b], ys[a:b])) for a, b in zip(bounds, bounds[1:])]


def image_annotations(perception: Perception, t: float) -> dict[str, Any]:
    """Fig. 10 on the camera frame (a ``foxglove.ImageAnnotations``): each object's box, its dashed
    3σ boxes and its info lines, coloured by level; the most uncertain drawn last, as in the
    annotated video."""
    objects = EnsembleObjects.from_records(perception.objects, perception.members, perception.class_names,
                                           num_classes=len(perception.class_names))
    stamp = _stamp(t)
    inner, outer = three_sigma_boxes(objects.boxes, objects.box_std)
    corners = _box_corners(objects.boxes).tolist()
    dashes = dashed_boxes(np.stack([outer, inner], axis=1))    # outer then inner, object by object
    points, texts = [], []
    line_loop, line_list = int(PointsAnnotationType.LINE_LOOP), int(PointsAnnotationType.LINE_LIST)
    info = info_lines(objects)
    for i in np.argsort(objects.penalized_entropy, kind="stable").tolist():
        colour = _LEVEL_WIRE[int(objects.level[i])]
        points.append({**_WIRE["points"], "timestamp": stamp, "type": line_loop, "points": _points2(corners[i]),
                       "outline_color": colour, "thickness": 2.0})
        for sigma_box in dashes[2 * i:2 * i + 2]:
            points.append({**_WIRE["points"], "timestamp": stamp, "type": line_list, "points": sigma_box,
                           "outline_color": colour, "thickness": 1.0})
        lines = info[i]
        (x1, y1), _, (_, y2), _ = corners[i]
        top = y1 - (_FONT_PX + 2) * len(lines)
        top = top if top >= 0 else y2 + 2
        texts += [{"timestamp": stamp, "position": {"x": x1, "y": top + (_FONT_PX + 2) * (k + 1)}, "text": text,
                   "font_size": _FONT_PX, "text_color": colour, "background_color": _LABEL_BACKGROUND}
                  for k, text in enumerate(lines)]
    return {"circles": [], "points": points, "texts": texts}


def _body(class_name: str) -> tuple[float, float, float]:
    if class_name in VULNERABLE_CLASSES:
        return _VULNERABLE_BODY
    return _VEHICLE_BODY if class_name in _VEHICLES else _SMALL_BODY


def _line(kind: LineType, points: list[dict[str, float]], colour: dict, thickness: float) -> dict[str, Any]:
    return {**_WIRE["line"], "type": int(kind), "thickness": thickness, "points": points, "color": colour}


def _pose(x: float, y: float, z: float, orientation: dict = _NO_ROTATION) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": orientation}


def _text(x: float, y: float, z: float, text: str, colour: dict) -> dict[str, Any]:
    return {"pose": _pose(round(x, 3), round(y, 3), z), "billboard": True, "font_size": 14.0, "scale_invariant": True,
            "color": colour, "text": text}


def road_stretch(x: float) -> int:
    """Which stretch of road the top view draws while the ego vehicle is at ``x``, m."""
    return math.floor(x / _ROAD_STRETCH_M)


def road_update(setup: SceneSetup, stretch: int, t: float) -> dict[str, Any]:
    """The road of :func:`road_stretch` ``stretch`` (a ``foxglove.SceneUpdate`` for ``ROAD_TOPIC``),
    its lane lines and shoulder: while the ego vehicle is on it, at least ``_BEHIND_M`` behind and
    ``_AHEAD_M`` ahead of it. It replaces the previous stretch (the same entity id)."""
    road = setup.road
    x0 = stretch * _ROAD_STRETCH_M - _BEHIND_M
    x1 = (stretch + 1) * _ROAD_STRETCH_M + _AHEAD_M
    surface = [(x0, road.right_edge), (x1, road.right_edge), (x1, road.left_edge),
               (x0, road.right_edge), (x1, road.left_edge), (x0, road.left_edge)]
    lines = [_line(LineType.LINE_STRIP, _points3([(x0, y), (x1, y)]), _WHITE, 0.15)
             for y in (road.right_edge, road.left_edge)]
    if road.shoulder > 0:   # the ego lane's right line, between the lane and its shoulder
        lines.append(_line(LineType.LINE_STRIP, _points3([(x0, road.lane_line(0)), (x1, road.lane_line(0))]),
                           _WHITE, 0.12))
    period = _LANE_DASH_M + _LANE_GAP_M
    first = math.floor(x0 / period)   # dashes fixed on the road, not moving with the ego vehicle
    dashes = [(x, road.lane_line(i)) for i in range(1, road.lanes)
              for k in range(first, math.ceil(x1 / period)) for x in (k * period, k * period + _LANE_DASH_M)]
    if dashes:
        lines.append(_line(LineType.LINE_LIST, _points3(np.round(dashes, 3).tolist()), _WHITE, 0.12))
    triangles = {**_WIRE["triangles"], "pose": _pose(0.0, 0.0, -0.02),
                 "points": _points3(np.round(surface, 3).tolist()), "color": _ROAD_GREY}
    entity = {**_WIRE["entity"], "timestamp": _stamp(t), "id": "road", "lines": lines, "triangles": (triangles,)}
    return {"deletions": [], "entities": [entity]}


def _ego(setup: SceneSetup, step: Step, stamp: dict) -> dict[str, Any]:
    v = setup.vehicle
    state = step.state.state if step.state is not None else "-"
    cube = {"pose": _pose(0.0, 0.0, 0.75), "size": {"x": v.length, "y": v.width, "z": 1.5}, "color": _EGO_BLUE}
    return {**_WIRE["entity"], "timestamp": stamp, "frame_id": setup.ego_frame, "id": "ego", "frame_locked": True,
            "cubes": (cube,), "texts": (_text(0.0, 0.0, 2.2, f"{setup.run} {step.vehicle.u:.1f} m/s {state}", _WHITE),)}


def _tracks(setup: SceneSetup, tracks: Sequence[TrackState], stamp: dict) -> list[dict[str, Any]]:
    """Each track's entity: its body, its label and its three outlines (the ±2σ spread, the field
    footprint, the d_req band), every track's outlines made in one array pass (numpy's fixed cost
    per call paid once per step, not per track)."""
    sizes = []
    for track in tracks:
        length, width, height = _body(track.class_name)
        # The planner plans a class it has no field for as a person (sotif.runtime.loop): so does the scene.
        planned_as = track.class_name if track.class_name in PESOTIF_CLASSES else "person"
        lam_x, lam_y = field_size(planned_as, track.level, setup.uncertainty_aware, setup.fields)
        d_req = required_clearance(planned_as, track.level, track.sigma_y, _CLEARANCE)
        band = width / 2 + d_req + setup.vehicle.width / 2    # where the ego's centre line must not come
        sizes.append(((length, width, height), d_req,
                      ((max(2 * track.sigma_x, 0.05), max(2 * track.sigma_y, 0.05)), (lam_x, lam_y),
                       ((length + setup.vehicle.length) / 2, band))))
    half = np.repeat(np.array([s for _, _, s in sizes], dtype=np.float64).reshape(-1, 3, 2), _OUTLINE_SIZES, axis=1)
    centre = np.array([(track.x, track.y) for track in tracks], dtype=np.float64).reshape(-1, 1, 2)
    outlines = np.round(_OUTLINES * half + centre, 3)
    xs, ys = outlines[..., 0].tolist(), outlines[..., 1].tolist()   # per track, its outlines' points
    return [_track(track, body, d_req, x, y, stamp) for track, (body, d_req, _), x, y in zip(tracks, sizes, xs, ys)]


def _track(track: TrackState, body: tuple[float, float, float], d_req: float, xs: list[float], ys: list[float],
           stamp: dict) -> dict[str, Any]:
    colour = _LEVEL_WIRE[track.level]
    length, width, height = body
    heading = math.atan2(track.vy, track.vx) if (track.vx or track.vy) else 0.0
    spread, footprint, box = (zip(xs[a:b], ys[a:b]) for a, b in _OUTLINE_BOUNDS)
    lines = (_line(LineType.LINE_LOOP, _points3(spread), colour, 0.06),
             _line(LineType.LINE_LOOP, _points3(footprint), {**colour, "a": 0.5}, 0.05),
             _line(LineType.LINE_LOOP, _points3(box), _BAND_ORANGE, 0.08))
    label = (f"#{track.id} {track.class_name} {track.score} {track.entropy:.2f} {LEVEL_NAMES[track.level]}\n"
             f"d_req {d_req:.2f} m")
    x, y = round(track.x, 3), round(track.y, 3)
    cube = {"pose": _pose(x, y, height / 2, to_json(Quaternion.yaw(heading))),
            "size": {"x": length, "y": width, "z": height}, "color": colour}
    return {**_WIRE["entity"], "timestamp": stamp, "id": f"track/{track.id}", "lines": lines,
            "metadata": ({"key": "class", "value": track.class_name},
                         {"key": "level", "value": LEVEL_NAMES[track.level]},
                         {"key": "d_req_m", "value": f"{d_req:.3f}"}),
            "cubes": (cube,), "texts": (_text(track.x, track.y, height + 0.6, label, colour),)}


def _plan(step: Step, stamp: dict) -> dict[str, Any]:
    xs, ys = np.round(np.asarray(step.plan.trajectory, dtype=np.float64).reshape(-1, 2), 3).T.tolist()
    return {**_WIRE["entity"], "timestamp": stamp, "id": "plan",
            "lines": (_line(LineType.LINE_STRIP, _points3(zip(xs, ys)), _PLAN_GREEN, 0.12),)}


def scene_update(setup: SceneSetup, step: Step) -> dict[str, Any]:
    """The top view of one step in the ``map`` frame (a ``foxglove.SceneUpdate``): the ego vehicle,
    its planned path and every track; it replaces the previous step's entities on its topic (the
    road has its own, :func:`road_update`)."""
    stamp = _stamp(step.t)
    entities = [_ego(setup, step, stamp), _plan(step, stamp)]
    entities += _tracks(setup, step.tracks.tracks if step.tracks else [], stamp)
    return {"deletions": [{"timestamp": stamp, "type": int(SceneEntityDeletionType.ALL), "id": ""}],
            "entities": entities}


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


class RunViews:
    """The Foxglove views of one run's steps, handed to :meth:`messages` in order; it remembers
    the stretch of road last drawn, which is drawn again only when the ego vehicle reaches the
    next (the road does not change: redrawing it every step was a third of the scene's JSON)."""

    def __init__(self, setup: SceneSetup):
        self.setup = setup
        self._stretch: int | None = None

    def messages(self, step: Step) -> Iterator[tuple[str, Any]]:
        """(topic within the run, message) of every Foxglove view of ``step``, each built only when
        the one before has been taken (the log's writer pauses between them while the loop's
        members run)."""
        if step.image is not None and step.perception is not None:
            yield ImageAnnotations.TOPIC, image_annotations(step.perception, step.t)
        yield FrameTransform.TOPIC, ego_transform(self.setup, step)
        stretch = road_stretch(step.vehicle.X)
        if stretch != self._stretch:
            self._stretch = stretch
            yield ROAD_TOPIC, road_update(self.setup, stretch, step.t)
        yield SceneUpdate.TOPIC, scene_update(self.setup, step)
        for event in step.events:
            yield Log.TOPIC, log_entry(self.setup, event, step.t)

# ------------------------------------------------------------------------------- the layout
LAYOUT_NAME = "foxglove_layout.json"
_TEMPLATE_RUN = "puadm"


def layout(runs: Sequence[str]) -> dict[str, Any]:
    """The shipped Foxglove layout (``sotif/assets/foxglove/layout.json``, drawn for a run named
    ``puadm``) for a log's ``runs``: the camera with its annotations, the top view following the
    first run's ego vehicle, its risk terms and the worker's E* over time, its supervisor states
    and log; every further run's scene and road join the top view and its overall risk the risk
    plot."""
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
        for topic in (ROAD_TOPIC, SceneUpdate.TOPIC):
            panels["3D!sotif-top-view"]["topics"][f"/{run}{topic}"] = {"visible": True}
        panels["Plot!sotif-risk"]["paths"].append({"value": f"/{run}/risk.overall", "enabled": True,
                                                   "timestampMethod": "receiveTime", "label": f"{run} overall"})
    return out

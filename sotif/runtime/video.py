"""The annotated video of a run, drawn from its log for a safety engineer (issue #12, item 6).

Each logged camera frame is upscaled to at least :data:`MIN_WIDTH` pixels (perception ran on the
frame as logged, at the ensemble's input size) and gets:

- every confirmed track's box coloured by its level as in Fig. 10 (white low, yellow medium, red
  high) with one label — track id, class, the filtered risk score (E* by default), level, d/T
  (members that detected it / members) and range — placed where it overlaps no other label (above
  the box, below, beside, then stacked upwards; a leader line joins a label set off its box);
- the MPC's planned path projected onto the road (the ego body's width, the planned centre line);
- a HUD: time, speed, supervisor state and the reason of its last transition, overall risk;
- a bird's-eye inset (lateral scale exaggerated): the lanes, the ego body, its planned path, each
  track with its potential field (the 1-σ ellipse λ_x × λ_y of eqs 8-11, the planner's own sizes)
  and its d_req band (:func:`sotif.planning.clearance.required_clearance`), and the scenario's key
  actors where the world knows them (hollow), so the worker stays in view until the pass even
  after leaving the camera's field of view.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sotif.perception.render import LEVEL_COLOURS_BGR
from sotif.planning.clearance import required_clearance
from sotif.planning.field import FieldConfig, Road, field_size
from sotif.planning.vehicle import VehicleParams
from sotif.quantify.scores import DEFAULT_SCORE
from sotif.quantify.types import LEVEL_NAMES, PESOTIF_CLASSES
from sotif.runtime.loop import LoopConfig
from sotif.runtime.session import RunOptions
from sotif.scenario.geometry import to_ego
from sotif.scenario.record import RunRecord, Step, TrackState
from sotif.synth.camera import Camera, camera_for_fov

MIN_WIDTH = 960
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_HUD_BG = (24, 24, 24)
_PATH_COLOUR = (255, 160, 0)      # BGR: the planned path, in both views
_TRUTH_COLOUR = (80, 220, 80)
_INSET_BEHIND_M, _INSET_AHEAD_M = 8.0, 42.0
# OpenCV's fonts draw ASCII only.
_ASCII = str.maketrans({"≥": ">=", "≤": "<=", "→": "->", "σ": "s", "θ": "th", "·": "*", "…": "..."})


def _ascii(text: str) -> str:
    return text.translate(_ASCII).encode("ascii", "replace").decode("ascii")


@dataclass(frozen=True)
class VideoSetup:
    """What the drawing needs besides the steps: how the logged frame was seen and the road."""

    camera: Camera                # at the logged frame's size
    camera_ahead_m: float         # camera ahead of the ego CG
    road: Road
    uncertainty_aware: bool       # PUADM's fields grow with the level, the baseline's do not
    vehicle: VehicleParams = VehicleParams()
    field: FieldConfig = FieldConfig()


def setup_for(run: RunRecord, width: int, height: int, road: Road | None) -> VideoSetup:
    """The camera and road a run was driven with, from its log (the loop's defaults where the log
    predates a setting)."""
    config = run.info.config or {}
    ranging = config.get("loop", {}).get("ranging", {})
    ahead = float(ranging.get("camera_ahead_of_cg_m", LoopConfig().ranging.camera_ahead_of_cg_m))
    if run.info.scenario is not None:   # the synthetic world's camera at the rendered size (model_camera)
        camera = Camera().scaled(width, height)
    else:
        camera = camera_for_fov(width, height, RunOptions.camera_hfov_deg, mount_height=RunOptions.camera_height_m)
    return VideoSetup(camera, ahead, road or Road(3.5, 2), run.info.planner == "puadm")


def _score_symbol(track: TrackState) -> str:
    return "E*" if track.score == DEFAULT_SCORE else track.score


def track_label(track: TrackState) -> str:
    return (f"#{track.id} {track.class_name} {_score_symbol(track)} {track.entropy:.2f} "
            f"{LEVEL_NAMES[track.level]} {track.detected}/{track.members} {track.range:.0f}m")


def _overlaps(a: Sequence[int], b: Sequence[int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def place_labels(boxes: Sequence[Sequence[float]], sizes: Sequence[tuple[int, int]], width: int,
                 height: int, top: int = 0) -> list[tuple[int, int, int, int]]:
    """A rectangle per label (xyxy px, inside ``[0, width] × [top, height]``) that overlaps no
    other label: the first free of above / below / right of / left of its box, else stacked
    upwards, then downwards, from above the box. Labels are placed nearest first (largest box
    bottom), so the objects closest to the vehicle keep their label on their box."""
    placed: dict[int, tuple[int, int, int, int]] = {}
    for i in sorted(range(len(boxes)), key=lambda k: -boxes[k][3]):
        x1, y1, x2, y2 = (int(round(v)) for v in boxes[i])
        w, h = sizes[i]

        def fit(x: int, y: int, w: int = w, h: int = h) -> tuple[int, int, int, int]:
            x = min(max(x, 0), max(width - w, 0))
            y = min(max(y, top), max(height - h, top))
            return x, y, x + w, y + h

        candidates = [fit(x1, y1 - h - 2), fit(x1, y2 + 2), fit(x2 + 2, y1), fit(x1 - w - 2, y1)]
        candidates += [fit(x1, y1 - h - 2 - k * (h + 2)) for k in range(1, height // max(h, 1) + 1)]
        candidates += [fit(x1, y2 + 2 + k * (h + 2)) for k in range(1, height // max(h, 1) + 1)]
        chosen = next((c for c in candidates if not any(_overlaps(c, p) for p in placed.values())), candidates[0])
        placed[i] = chosen
    return [placed[i] for i in range(len(boxes))]


def _ground_pixels(setup: VideoSetup, step: Step, points: np.ndarray, scale: float) -> np.ndarray | None:
    """Road-frame (X, Y) points on the ground → pixels of the upscaled frame; None when fewer than
    two lie ahead of the camera."""
    v = step.vehicle
    ahead, left = to_ego(points[:, 0], points[:, 1], v.X, v.Y, v.phi)
    ahead = np.asarray(ahead) - setup.camera_ahead_m
    keep = ahead > 1.0
    if keep.sum() < 2:
        return None
    uv, _ = setup.camera.project(np.stack([ahead[keep], np.asarray(left)[keep], np.zeros(int(keep.sum()))], axis=-1))
    return np.round(uv * scale).astype(np.int32)


def _draw_planned_path(canvas: np.ndarray, setup: VideoSetup, step: Step, scale: float) -> None:
    path = np.asarray(step.plan.trajectory, dtype=float).reshape(-1, 2)
    if len(path) < 2:
        return
    heading = np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0]))
    half = setup.vehicle.width / 2
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    left = _ground_pixels(setup, step, path + half * normal, scale)
    right = _ground_pixels(setup, step, path - half * normal, scale)
    centre = _ground_pixels(setup, step, path, scale)
    if left is not None and right is not None and len(left) == len(right):
        band = canvas.copy()
        cv2.fillPoly(band, [np.concatenate([left, right[::-1]])], _PATH_COLOUR, cv2.LINE_AA)
        cv2.addWeighted(band, 0.25, canvas, 0.75, 0, dst=canvas)
    if centre is not None:
        cv2.polylines(canvas, [centre], False, _PATH_COLOUR, 2, cv2.LINE_AA)


def hud(width: int, run_name: str, step: Step, reason: str) -> np.ndarray:
    """The strip above the camera view: time, speed, supervisor state, overall risk; the reason."""
    state = step.state.state if step.state else "-"
    risk = step.risk.overall if step.risk else float("nan")
    lines = [f"{run_name}  t {step.t:5.2f} s   speed {step.vehicle.u:4.1f} m/s   state {state}   "
             f"overall risk {risk:.2f}", _ascii(f"state reason: {reason}")]
    line_h = 22
    strip = np.full((line_h * len(lines) + 8, width, 3), _HUD_BG, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(strip, text, (8, line_h * (k + 1)), _FONT, 0.55 if k == 0 else 0.48,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def _draw_tracks(canvas: np.ndarray, tracks: Sequence[TrackState], scale: float) -> None:
    font_scale, thickness = 0.5, 1
    texts = [_ascii(track_label(tr)) for tr in tracks]
    sizes = []
    for text in texts:
        (w, h), base = cv2.getTextSize(text, _FONT, font_scale, thickness)
        sizes.append((w + 8, h + base + 6))
    boxes = [[v * scale for v in tr.box] for tr in tracks]
    spots = place_labels(boxes, sizes, canvas.shape[1], canvas.shape[0])
    # The most uncertain last, so a red box is never hidden under a white one.
    for i in sorted(range(len(tracks)), key=lambda k: tracks[k].level):
        colour = LEVEL_COLOURS_BGR[tracks[i].level]
        x1, y1, x2, y2 = (int(round(v)) for v in boxes[i])
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 2, cv2.LINE_AA)
        lx1, ly1, lx2, ly2 = spots[i]
        if not _overlaps((lx1, ly1 - 3, lx2, ly2 + 3), (x1, y1, x2, y2)):
            anchor = (min(max((x1 + x2) // 2, lx1), lx2), ly2 if ly2 <= y1 else ly1)
            cv2.line(canvas, anchor, ((x1 + x2) // 2, y1 if ly2 <= y1 else y2), colour, 1, cv2.LINE_AA)
        cv2.rectangle(canvas, (lx1, ly1), (lx2, ly2), (0, 0, 0), -1)
        cv2.rectangle(canvas, (lx1, ly1), (lx2, ly2), colour, 1)
        cv2.putText(canvas, texts[i], (lx1 + 4, ly2 - 6), _FONT, font_scale, colour, thickness, cv2.LINE_AA)


def birds_eye(width: int, setup: VideoSetup, step: Step, height: int = 190) -> np.ndarray:
    """The strip below the camera view: X (along the road) to the right from 8 m behind to 42 m
    ahead of the ego CG, Y (left of the road) up; the lateral scale is stretched to fill it."""
    road = setup.road
    panel = np.full((height, width, 3), 40, np.uint8)
    sx = width / (_INSET_BEHIND_M + _INSET_AHEAD_M)
    y_low, y_high = road.right_edge - 2.0, road.left_edge + 1.0
    sy = (height - 24) / (y_high - y_low)
    ego_x = step.vehicle.X

    def px(x, y) -> tuple[int, int]:
        return int(round((x - ego_x + _INSET_BEHIND_M) * sx)), int(round(20 + (y_high - y) * sy))

    cv2.putText(panel, _ascii(f"bird's-eye view (lateral scale x{sy / sx:.1f}): ego, planned path, tracks with "
                              "their fields (1-sigma) and d_req; hollow green: the key actor's true position"),
                (6, 14), _FONT, 0.42, (230, 230, 230), 1, cv2.LINE_AA)
    lo, hi = px(ego_x - _INSET_BEHIND_M, 0)[0], px(ego_x + _INSET_AHEAD_M, 0)[0]
    for i in range(road.lanes + 1):
        y = px(ego_x, road.lane_line(i))[1]
        if 0 < i < road.lanes:
            for start in range(lo, hi, 24):
                cv2.line(panel, (start, y), (start + 12, y), (200, 200, 200), 1)
        else:
            cv2.line(panel, (lo, y), (hi, y), (230, 230, 230), 1)
    if road.shoulder > 0:
        y = px(ego_x, road.right_edge)[1]
        cv2.line(panel, (lo, y), (hi, y), (150, 150, 150), 1)
    for metres in range(0, int(_INSET_AHEAD_M) + 1, 10):
        x = px(ego_x + metres, 0)[0]
        cv2.putText(panel, f"{metres} m", (x + 2, height - 4), _FONT, 0.35, (170, 170, 170), 1, cv2.LINE_AA)
    path = np.asarray(step.plan.trajectory, dtype=float).reshape(-1, 2)
    if len(path) >= 2:
        cv2.polylines(panel, [np.array([px(x, y) for x, y in path], np.int32)], False, _PATH_COLOUR, 2, cv2.LINE_AA)
    half_l, half_w = setup.vehicle.length / 2, setup.vehicle.width / 2
    c, s = math.cos(step.vehicle.phi), math.sin(step.vehicle.phi)
    body = [(step.vehicle.X + dx * c - dy * s, step.vehicle.Y + dx * s + dy * c)
            for dx, dy in ((half_l, half_w), (half_l, -half_w), (-half_l, -half_w), (-half_l, half_w))]
    cv2.fillPoly(panel, [np.array([px(x, y) for x, y in body], np.int32)], (255, 200, 120), cv2.LINE_AA)
    tracks = sorted(step.tracks.tracks if step.tracks else [], key=lambda tr: tr.level)
    for tr in tracks:
        colour = LEVEL_COLOURS_BGR[tr.level]
        name = tr.class_name if tr.class_name in PESOTIF_CLASSES else "person"
        lx, ly = field_size(name, tr.level, setup.uncertainty_aware, setup.field)
        centre = px(tr.x, tr.y)
        cv2.ellipse(panel, centre, (max(1, int(lx * sx)), max(1, int(ly * sy))), 0, 0, 360, colour, 1, cv2.LINE_AA)
        d_req = required_clearance(name, tr.level)
        for side in (1, -1):   # the ego body stays outside this band while alongside the object
            y = px(tr.x, tr.y + side * d_req)[1]
            cv2.line(panel, (centre[0] - int(sx), y), (centre[0] + int(sx), y), colour, 2, cv2.LINE_AA)
        cv2.circle(panel, centre, 4, colour, -1, cv2.LINE_AA)
    labelled: list[tuple[int, int, int, int]] = []
    for tr in sorted(tracks, key=lambda tr: tr.x):   # nearest first keeps its label where labels collide
        name = tr.class_name if tr.class_name in PESOTIF_CLASSES else "person"
        text = f"#{tr.id} d_req {required_clearance(name, tr.level):.1f} m"
        (w, h), _ = cv2.getTextSize(text, _FONT, 0.38, 1)
        x, y = px(tr.x, tr.y)
        spot = next((r for r in ((x + 6, y - 6 - h - k * (h + 3), x + 6 + w, y - 6 - k * (h + 3)) for k in range(6))
                     if not any(_overlaps(r, o) for o in labelled)), None)
        if spot is not None:
            labelled.append(spot)
            cv2.putText(panel, text, (spot[0], spot[3]), _FONT, 0.38, LEVEL_COLOURS_BGR[tr.level], 1, cv2.LINE_AA)
    for actor in (step.truth.actors if step.truth else []):
        if actor.key:
            cv2.circle(panel, px(actor.x, actor.y), 7, _TRUTH_COLOUR, 1, cv2.LINE_AA)
    return panel


def annotate(step: Step, image: np.ndarray, setup: VideoSetup, run_name: str, reason: str) -> np.ndarray:
    """One video frame: ``image`` (the logged camera frame) upscaled and annotated (module doc)."""
    h, w = image.shape[:2]
    scale = float(max(1, math.ceil(MIN_WIDTH / w)))
    canvas = cv2.resize(image, (int(w * scale), int(h * scale)), interpolation=cv2.INTER_LINEAR)
    _draw_planned_path(canvas, setup, step, scale)
    _draw_tracks(canvas, step.tracks.tracks if step.tracks else [], scale)
    return np.vstack([hud(canvas.shape[1], run_name, step, reason), canvas,
                      birds_eye(canvas.shape[1], setup, step)])


def annotated_frames(run: RunRecord, road: Road | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """(t, picture) of every logged camera frame of ``run``, in order."""
    setup: VideoSetup | None = None
    reason = "start of the run"
    for step in run.steps:
        if step.state is not None and step.state.transition is not None:
            reason = f"{step.state.transition.source} -> {step.state.transition.target}: {step.state.transition.reason}"
        if step.image is None:
            continue
        image = cv2.imdecode(np.frombuffer(step.image.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            continue
        if setup is None:
            setup = setup_for(run, image.shape[1], image.shape[0], road)
        yield step.t, annotate(step, image, setup, run.name, reason)

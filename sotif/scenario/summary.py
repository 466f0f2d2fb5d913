"""How a run is summarised, for any scenario: the outcome measures about its key actors (passed or
stopped, clearance against d_req, lane departure, collision), and which track perception kept on an
actor (and how uncertain it was) step by step."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sotif.planning.clearance import required_clearance
from sotif.planning.occupancy import occupies
from sotif.planning.vehicle import IU, VehicleParams
from sotif.quantify.nms import box_iou
from sotif.scenario.geometry import ego_pose, is_past, to_ego
from sotif.scenario.record import ActorState, RunRecord, Step, TrackState
from sotif.synth.world import VEHICLE_SIZE

EVASION_THRESHOLD_M = 0.1    # lateral offset from the lane centre that counts as evading
TRACK_MATCH_IOU = 0.2        # a track closer to an actor's rendered box than this is not on it
STANDSTILL_MPS = 0.1         # the ego vehicle stands when slower than this
# The MPC keeps d_req through a heavily weighted slack, not exactly, and the plant is not the
# model it plans on: a gap short of d_req by less than this still meets it.
CLEARANCE_TOLERANCE_M = 0.005

# What perception reported about a key actor at step k: (class name, eq 5 level), None if nothing.
Reading = Callable[[int, ActorState], "tuple[str, int] | None"]


def _quantile(values: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if len(values) else None


def _round(value, ndigits: int = 4) -> float | None:
    return None if value is None else round(float(value), ndigits)


def reported_reading(record: RunRecord, scenario) -> Reading | None:
    """What perception told the planner about a key actor: the track on it (the latest one up to
    step k) in a run with perception in the loop, the scripted case's label in a scripted run,
    None when the record says neither."""
    if record.has_perception:
        def tracked(k: int, actor: ActorState) -> tuple[str, int] | None:
            for step in reversed(record.steps[:k + 1]):
                track = track_on(step, actor.ident)
                if track is not None:
                    return track.class_name, track.level
            return None
        return tracked
    if record.info.case is not None:
        label = scenario.scripted_case(record.info.case).label
        t = record.t
        return lambda k, actor: label(float(t[k]), actor)
    return None


def _rectangles_overlap(a, b) -> np.ndarray:
    """Whether oriented rectangles ``(x, y, heading, half_length, half_width)`` (arrays broadcast)
    overlap: the separating-axis test on both rectangles' axes."""
    def axes(heading):
        return (np.cos(heading), np.sin(heading)), (-np.sin(heading), np.cos(heading))

    def reach(rect, nx, ny):   # the rectangle's half extent along the direction (nx, ny)
        (ux, uy), (vx, vy) = axes(rect[2])
        return rect[3] * np.abs(ux * nx + uy * ny) + rect[4] * np.abs(vx * nx + vy * ny)

    dx, dy = np.subtract(b[0], a[0]), np.subtract(b[1], a[1])
    overlap = np.ones(np.broadcast(dx, dy).shape, dtype=bool)
    for nx, ny in axes(a[2]) + axes(b[2]):
        overlap &= np.abs(dx * nx + dy * ny) <= reach(a, nx, ny) + reach(b, nx, ny)
    return overlap


def _contact(everyone: list[list[ActorState]], X, Y, phi, half_l: float, half_w: float) -> list[str]:
    """The actors (by name, else class) the ego body at the poses touches at the same step, in
    ident order: a vehicle is its rectangle, anything else its disc."""
    trails: dict[int, list[tuple[int, ActorState]]] = {}
    for k, row in enumerate(everyone):
        for actor in row:
            trails.setdefault(actor.ident, []).append((k, actor))
    touched = []
    for ident in sorted(trails):
        trail = trails[ident]
        k = np.array([step for step, _ in trail])
        x, y, heading, radius = (np.array([getattr(a, name) for _, a in trail])
                                 for name in ("x", "y", "heading", "radius"))
        cls = trail[0][1].cls
        if cls in VEHICLE_SIZE:
            length, width, _ = VEHICLE_SIZE[cls]
            touching = _rectangles_overlap((X[k], Y[k], phi[k], half_l, half_w), (x, y, heading, length / 2, width / 2))
        else:
            along, across = to_ego(x, y, X[k], Y[k], phi[k])
            touching = np.hypot(np.maximum(np.abs(along) - half_l, 0.0),
                                np.maximum(np.abs(across) - half_w, 0.0)) < radius
        if touching.any():
            touched.append(trail[0][1].name or cls)
    return touched


def clearance_summary(record: RunRecord, scenario, vehicle: VehicleParams | None = None) -> dict[str, Any]:
    """The per-planner numbers of ``summary.json`` (distances in m, speeds in m/s, times in s and
    ms), over the scenario's key actors (the README's "Outcome measures" defines each).

    The ego body is a rectangle, an actor's a disc (a vehicle's its rectangle, for contact);
    "alongside" means the two bodies overlap along the ego's axis; the pass is the first step at
    which the ego CG draws level with a key actor.
    """
    vehicle = vehicle or VehicleParams()
    half_l, half_w = vehicle.length / 2, vehicle.width / 2
    road = scenario.road
    t, states = record.t, record.states
    everyone = [scenario.actors(float(tk)) for tk in t]
    keys = [sorted((a for a in row if a.key), key=lambda a: a.ident) for row in everyone]
    ax, ay, radius = (np.array([[getattr(a, k) for a in row] for row in keys]).reshape(len(t), -1)
                      for k in ("x", "y", "radius"))
    X, Y, phi = ego_pose(states)
    along, across = to_ego(ax, ay, X[:, None], Y[:, None], phi[:, None])
    outside = np.hypot(np.maximum(np.abs(along) - half_l, 0.0), np.maximum(np.abs(across) - half_w, 0.0))
    alongside = np.abs(along) <= half_l + radius
    gaps = (np.abs(across) - half_w - radius)[alongside]
    min_gap = float(gaps.min()) if gaps.size else None
    offset = Y - road.lane_centre(0)
    level = np.flatnonzero((X[:, None] >= ax).any(axis=1))
    pass_index = int(level[0]) if level.size else None
    got_past = is_past(along, half_l, radius).any(axis=0)
    passed = bool(ax.shape[1]) and bool(got_past.all())
    speed = states[:, IU]

    # d_req of what perception reported at the pass or, never level, at the closest approach; the
    # uncertainty-aware reading for every planner, so the baseline is held to the same gap.
    reading = reported_reading(record, scenario)
    required = None
    if reading is not None and outside.size:
        moment = pass_index if pass_index is not None else int(np.argmin((outside - radius).min(axis=1)))
        reports = [reading(moment, actor) for actor in keys[moment]]
        if all(r is not None for r in reports):
            required = max(required_clearance(cls, lvl) for cls, lvl in reports)

    collided_with = _contact(everyone, X, Y, phi, half_l, half_w)
    collision = bool(collided_with)
    clearance_met = None if required is None else bool(
        not collision and (min_gap is None or min_gap >= required - CLEARANCE_TOLERANCE_M))

    # A stop and hold before the worker counts whenever it happened: a planner that waits for the
    # adjacent lane to clear and then sets off to pass may still be short of the worker when the
    # run ends (docs/fidelity.md, the scenario space).
    stopped_before = None
    standing = (speed < STANDSTILL_MPS) & (along[:, ~got_past] > 0).all(axis=1) if ax.shape[1] else None
    if not passed and standing is not None and standing.any():
        stopped_before = float((along - half_l - radius)[standing][:, ~got_past].min())

    reach = half_l * np.abs(np.sin(phi)) + half_w * np.abs(np.cos(phi))   # the body's half extent across the road
    over_line = Y + reach - road.lane_line(1)
    departure = max(0.0, float(over_line.max()), float((road.right_edge - (Y - reach)).max()))
    ego_vx = speed * np.cos(phi)
    occupied = np.array([any(_occupies(a, road, X[k], ego_vx[k]) for a in row) for k, row in enumerate(everyone)])
    entered = bool(((over_line > 0) & occupied).any())

    evading = np.flatnonzero(np.abs(offset) > EVASION_THRESHOLD_M)
    if pass_index is not None:
        evading = evading[evading < pass_index]
    solve_ms, step_ms = (record.plan_values(name, planned_only=True) for name in ("solve_ms", "step_ms"))
    return {
        "passed": passed,
        "speed_at_pass_mps": _round(speed[pass_index]) if pass_index is not None else None,
        "min_lateral_clearance_m": _round(min_gap),
        "required_clearance_m": _round(required),
        "clearance_met": clearance_met,
        "stopped_before_m": _round(stopped_before),
        "lane_departure_m": round(departure, 4),
        "entered_occupied_lane": entered,
        "collision": collision,
        "collided_with": collided_with,
        "min_distance_m": _round(max((outside - radius).min(), 0.0)) if outside.size else None,
        "max_lateral_offset_m": round(float(np.abs(offset).max()), 4),
        "evasion_onset_s": _round(t[evading[0]]) if evading.size else None,
        "solve_ms_median": _quantile(solve_ms, 50),
        "solve_ms_p99": _quantile(solve_ms, 99),
        "step_ms_median": _quantile(step_ms, 50),
        "step_ms_p99": _quantile(step_ms, 99),
        "lateral_offset_at_pass_m": _round(offset[pass_index]) if pass_index is not None else None,
        "pass_time_s": _round(t[pass_index]) if pass_index is not None else None,
        "fallback_steps": record.fallback_steps,
        "steps": len(record),
        "solver": record.info.solver,
    }


def _occupies(actor: ActorState, road, ego_x: float, ego_vx: float) -> bool:
    """Whether ``actor`` (not a key actor) is traffic in the lane left of the ego lane that
    occupies it for the ego vehicle at ``ego_x`` moving at ``ego_vx`` along X (the planner's
    definition, :func:`sotif.planning.occupancy.occupies`)."""
    if actor.key or road.lanes < 2 or not road.lane_line(1) <= actor.y <= road.lane_line(2):
        return False
    return bool(occupies(actor.x - ego_x, actor.speed * np.cos(actor.heading), ego_vx))


def track_on(step: Step, ident: int) -> TrackState | None:
    """The track on actor ``ident`` in ``step``: the best IoU with its rendered box, if any."""
    if step.truth is None or step.tracks is None or not step.tracks.tracks:
        return None
    actor = next((a for a in step.truth.actors if a.ident == ident), None)
    if actor is None or actor.box is None:
        return None
    tracks = step.tracks.tracks
    iou = box_iou(np.array([actor.box]), np.array([tr.box for tr in tracks]))[0]
    best = int(np.argmax(iou))
    return tracks[best] if iou[best] >= TRACK_MATCH_IOU else None


def posture_of(step: Step, ident: int) -> str | None:
    if step.truth is None:
        return None
    return next((a.posture for a in step.truth.actors if a.ident == ident), None)


def entropy_by_posture(record: RunRecord, ident: int) -> dict[str, dict]:
    """Mean filtered and per-frame entropy, and traffic-cone share, of the track on actor
    ``ident``, per posture of the actor."""
    rows: dict[str, list[TrackState]] = {}
    for step in record.steps:
        track, posture = track_on(step, ident), posture_of(step, ident)
        if track is not None and posture is not None:
            rows.setdefault(posture, []).append(track)
    return {p: {"frames": len(v), "mean_filtered_entropy": round(float(np.mean([x.entropy for x in v])), 4),
                "mean_raw_entropy": round(float(np.mean([x.raw_entropy for x in v])), 4),
                "traffic_cone_share": round(float(np.mean([x.class_name == "traffic_cone" for x in v])), 4)}
            for p, v in rows.items()}

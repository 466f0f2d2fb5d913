"""How a run is summarised, for any scenario: clearance to its key actors, and which track
perception kept on an actor (and how uncertain it was) step by step."""

from __future__ import annotations

from typing import Any

import numpy as np

from sotif.planning.vehicle import IX, IY, VehicleParams
from sotif.quantify.nms import box_iou
from sotif.scenario.geometry import ego_pose, to_ego
from sotif.scenario.record import RunRecord, Step, TrackState

EVASION_THRESHOLD_M = 0.1   # lateral offset from the lane centre that counts as evading
TRACK_MATCH_IOU = 0.2       # a track closer to an actor's rendered box than this is not on it


def _quantile(values: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if len(values) else None


def _round(value, ndigits: int = 4) -> float | None:
    return None if value is None else round(float(value), ndigits)


def clearance_summary(record: RunRecord, scenario, vehicle: VehicleParams | None = None) -> dict[str, Any]:
    """The per-planner numbers of ``summary.json`` (distances in m, times in s and ms), over the
    scenario's key actors.

    ``min_distance_m`` is between the ego body (a rectangle) and an actor's body (a disc), 0 on
    contact; ``min_lateral_clearance_m`` is the lateral gap between the two bodies while they
    overlap along the road (negative: they overlap laterally too), null if they never do;
    ``evasion_onset_s`` is when the lateral offset first exceeds 0.1 m, null if it never does;
    ``pass_time_s`` when the ego CG first draws level with a key actor.
    """
    vehicle = vehicle or VehicleParams()
    half_l, half_w = vehicle.length / 2, vehicle.width / 2
    t, states = record.t, record.states
    keys = [sorted((a for a in scenario.actors(tk) if a.key), key=lambda a: a.ident) for tk in t]
    ax, ay, radius = (np.array([[getattr(a, k) for a in row] for row in keys]).reshape(len(t), -1)
                      for k in ("x", "y", "radius"))
    X, Y, phi = (v[:, None] for v in ego_pose(states))
    along, across = to_ego(ax, ay, X, Y, phi)
    outside = np.hypot(np.maximum(np.abs(along) - half_l, 0.0), np.maximum(np.abs(across) - half_w, 0.0))
    alongside = np.abs(along) <= half_l + radius
    gaps = (np.abs(across) - half_w - radius)[alongside]
    offset = states[:, IY] - scenario.road.lane_centre(0)
    evading = np.flatnonzero(np.abs(offset) > EVASION_THRESHOLD_M)
    passed = np.flatnonzero((states[:, IX][:, None] >= ax).any(axis=1))
    solve_ms, step_ms = record.plan_values("solve_ms"), record.plan_values("step_ms")
    return {
        "max_lateral_offset_m": round(float(np.abs(offset).max()), 4),
        "min_distance_m": _round(max((outside - radius).min(), 0.0)) if outside.size else None,
        "min_lateral_clearance_m": _round(gaps.min()) if gaps.size else None,
        "evasion_onset_s": _round(t[evading[0]]) if evading.size else None,
        "collision": bool((outside < radius).any()),
        "solve_ms_median": _quantile(solve_ms, 50),
        "solve_ms_p99": _quantile(solve_ms, 99),
        "step_ms_median": _quantile(step_ms, 50),
        "step_ms_p99": _quantile(step_ms, 99),
        "lateral_offset_at_pass_m": _round(offset[passed[0]]) if passed.size else None,
        "pass_time_s": _round(t[passed[0]]) if passed.size else None,
        "fallback_steps": record.fallback_steps,
        "steps": len(record),
        "solver": record.info.solver,
    }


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

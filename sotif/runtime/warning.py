"""Warning accuracy of a closed-loop run (the paper's Fig. 5): per frame, should the scenario's key
actor (the sanitation worker) have been warned about, and was its track warned?

Ground truth comes from the synthetic world, never from the risk score being judged:

- **a posture the ensemble confuses.** For each posture the key actor takes in the run, the share
  of its frames in which the ensemble's per-frame output is *wrong* about it — no ensemble object
  overlaps its rendered box with IoU ≥ 0.5, or the best-overlapping one has another class than
  the actor's. A posture is *confused* when that share is at least ``CONFUSED_ERROR_SHARE`` (one
  in ten: a triggering condition in ISO 21448's sense, docs/fidelity.md). Every frame in a confused
  posture should warn (the risk lies in the posture, not in the frame's luck).
- **a wrong class.** A frame whose confirmed track on the actor carries another class than the
  actor's (e.g. the worker tracked as a traffic cone) should warn whatever the posture.

*Warned* is the track on the actor (:func:`sotif.scenario.summary.track_on`) at level medium or
high (eq 5 on the ensemble's thresholds, the level PUADM sizes its fields from); no confirmed track
on a visible actor is not a warning. Only frames in which the actor was rendered (has a box) count.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sotif.evaluation.video import WarningCounts
from sotif.quantify.nms import box_iou
from sotif.scenario.record import ActorState, RunRecord, Step
from sotif.scenario.summary import track_on

MATCH_IOU = 0.5            # an ensemble object on an actor overlaps its rendered box at least this much
CONFUSED_ERROR_SHARE = 0.1  # a posture is confused when the ensemble is wrong in at least one of ten of its frames
WARNED_LEVEL = 1           # medium


def _key_actors(step: Step) -> list[ActorState]:
    if step.truth is None:
        return []
    return [a for a in step.truth.actors if a.key and a.box is not None]


def perception_wrong(step: Step, actor: ActorState) -> bool:
    """Whether the frame's ensemble output missed ``actor`` or gave it another class."""
    p = step.perception
    if p is None or p.lost or not p.objects:
        return True
    boxes = np.array([o["box"] for o in p.objects], dtype=float).reshape(-1, 4)
    iou = box_iou(np.array([actor.box]), boxes)[0]
    best = int(np.argmax(iou))
    return bool(iou[best] < MATCH_IOU or p.objects[best]["class"] != actor.cls)


def posture_error_shares(run: RunRecord) -> dict[str, float]:
    """Per posture of the key actors, the share of frames the ensemble got them wrong."""
    wrong: dict[str, list[bool]] = {}
    for step in run.steps:
        for actor in _key_actors(step):
            wrong.setdefault(actor.posture or actor.cls, []).append(perception_wrong(step, actor))
    return {posture: round(float(np.mean(v)), 4) for posture, v in wrong.items()}


def warning_frames(run: RunRecord) -> list[dict[str, Any]]:
    """One row per (frame, key actor in view): time, actor, posture, should_warn and why, warned."""
    confused = {p for p, share in posture_error_shares(run).items() if share >= CONFUSED_ERROR_SHARE}
    rows = []
    for step in run.steps:
        for actor in _key_actors(step):
            track = track_on(step, actor.ident)
            posture = actor.posture or actor.cls
            reasons = ([f"posture {posture} confuses the ensemble"] if posture in confused else []) + (
                [f"tracked as {track.class_name}"] if track is not None and track.class_name != actor.cls else [])
            rows.append({"t": step.t, "actor": actor.ident, "posture": posture, "should_warn": bool(reasons),
                         "why": "; ".join(reasons),
                         "warned": track is not None and track.level >= WARNED_LEVEL,
                         "track": None if track is None else track.id})
    return rows


def warning_accuracy(run: RunRecord) -> dict[str, Any] | None:
    """``summary.json``'s ``warning_accuracy`` of a run: accuracy, confusion counts, and the
    postures' error shares the ground truth came from; None without ground truth."""
    rows = warning_frames(run)
    if not rows:
        return None
    counts = WarningCounts()
    for row in rows:
        counts.add(row["should_warn"], row["warned"])
    shares = posture_error_shares(run)
    return {**counts.record(), "posture_error_share": shares,
            "confused_postures": sorted(p for p, s in shares.items() if s >= CONFUSED_ERROR_SHARE)}

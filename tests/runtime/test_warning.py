"""Warning accuracy of a closed-loop run (sotif.runtime.warning): ground truth from the world —
a posture the ensemble gets wrong in at least one frame of ten, or a wrong class on the track — vs
the track's level."""

from __future__ import annotations

from sotif.runtime.warning import posture_error_shares, warning_accuracy, warning_frames
from sotif.scenario.record import (
    ActorState,
    Perception,
    Plan,
    RunInfo,
    RunRecord,
    Step,
    Tracks,
    TrackState,
    Truth,
    VehicleState,
)

BOX = [100.0, 60.0, 120.0, 110.0]
ELSEWHERE = [200.0, 60.0, 220.0, 110.0]


def step(k: int, posture: str, seen_as: str | None, track_class: str | None, level: int = 0,
         seen_at=BOX) -> Step:
    """Frame ``k``: the worker in ``posture``; the ensemble's object on it classed ``seen_as`` (None:
    missed); a confirmed track on it classed ``track_class`` at ``level`` (None: no track)."""
    objects = [] if seen_as is None else [{"box": seen_at, "class": seen_as}]
    tracks = [] if track_class is None else [TrackState(
        id=1, box=BOX, class_name=track_class, confidence=0.8, entropy=0.5, raw_entropy=0.5, level=level,
        detected=5, members=5, hits=5, misses=0, confirmed=True, born=0.0, x=20.0, y=-1.0, vx=0.0, vy=0.0,
        range=20.0, lateral=-1.0)]
    worker = ActorState(1, "person", 20.0, -1.0, key=True, posture=posture, box=BOX)
    cone = ActorState(10, "traffic_cone", 30.0, -2.0, box=ELSEWHERE)
    return Step(t=0.1 * k, perception=Perception(objects, ["person", "traffic_cone"], 5, False),
                tracks=Tracks(tracks), truth=Truth([worker, cone]),
                plan=Plan("ok", None, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, {}, 0.0, []),
                vehicle=VehicleState(0.1 * k, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def run_of(steps) -> RunRecord:
    return RunRecord("puadm", RunInfo("puadm", "realtime", 0.1, "sanitation-worker", {}), steps)


def test_confused_postures_come_from_the_ensembles_errors_not_from_a_list():
    steps = [step(k, "back", "person", "person") for k in range(10)]
    # Squatting: the ensemble misses the worker once and calls it a cone once in ten frames (0.2).
    steps += [step(10, "squatting", None, "person", 2), step(11, "squatting", "traffic_cone", "person", 2)]
    steps += [step(k, "squatting", "person", "person", 2 if k < 19 else 0) for k in range(12, 20)]
    # Bending: the object found lies beside the worker in one of eleven frames (< 0.1): not confused.
    steps += [step(20, "bending", "person", "person", 1, seen_at=ELSEWHERE)]
    steps += [step(k, "bending", "person", "person") for k in range(21, 31)]
    run = run_of(steps)
    assert posture_error_shares(run) == {"back": 0.0, "squatting": 0.2, "bending": round(1 / 11, 4)}
    accuracy = warning_accuracy(run)
    assert accuracy["confused_postures"] == ["squatting"]
    # back: 10 TN; squatting: 9 TP, 1 FN; bending: 1 FP (warned, yet perception was right often enough), 10 TN.
    assert (accuracy["true_positive"], accuracy["false_negative"], accuracy["false_positive"],
            accuracy["true_negative"]) == (9, 1, 1, 20)
    assert accuracy["accuracy"] == round(29 / 31, 4) and accuracy["frames"] == 31


def test_a_wrong_class_on_the_track_should_warn_in_any_posture():
    steps = [step(k, "back", "person", "person") for k in range(10)]
    steps += [step(10, "back", "person", "traffic_cone", 0), step(11, "back", "person", "traffic_cone", 1)]
    rows = warning_frames(run_of(steps))
    assert [(r["should_warn"], r["warned"]) for r in rows[-2:]] == [(True, False), (True, True)]
    assert rows[-1]["why"] == "tracked as traffic_cone"
    assert not any(r["should_warn"] for r in rows[:10])


def test_no_track_on_a_visible_worker_is_no_warning_and_only_key_actors_count():
    rows = warning_frames(run_of([step(0, "sitting", None, None)]))
    assert rows == [{"t": 0.0, "actor": 1, "posture": "sitting", "should_warn": True,
                     "why": "posture sitting confuses the ensemble", "warned": False, "track": None}]


def test_no_ground_truth_gives_no_warning_accuracy():
    bare = step(0, "back", "person", "person")
    bare.truth = None
    assert warning_accuracy(run_of([bare])) is None

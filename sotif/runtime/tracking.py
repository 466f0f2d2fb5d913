"""Tracking ensemble objects across frames, with the entropy and class filtered over time.

Association is class-agnostic on purpose: the scenario's failure is a worker whose class flips
between person and traffic_cone, and that must stay *one* track. Boxes are matched to the tracks'
constant-velocity predictions by IoU with the Hungarian algorithm, in a matching cascade that lets
the most recently matched tracks choose first (:meth:`Tracker._associate`).

Filtering (the paper's "simple filtering method", documented in docs/fidelity.md): the class vector
is an exponential moving average; the selected risk score (``EnsembleObjects.risk``: the penalised
entropy E* by default, the values the objects' levels follow) is an asymmetric one that follows a
rise fast and a fall slowly, so one confident frame does not wipe out a warning. A track that
misses a frame in view (or a frame that is lost) coasts on its prediction while its score grows
towards the score's maximum (:meth:`~sotif.quantify.scores.RiskScore.maximum`), and is dropped after
``max_misses`` frames, or after as many as it has matches if that is fewer: a track seen three
times that then vanishes is as likely a duplicate or a ghost as an object, and coasting twelve
frames its young velocity (σ ≈ 3 m/s) grew its ranged position's 3σ past a metre, which the
supervisor read as a clearance shortfall (docs/fidelity.md, warning accuracy). A track predicted
*out of the camera's view* (the caller says which: :meth:`sotif.runtime.ranging.Ranger.out_of_view`)
has left it, not been missed: it coasts with its score held — the miss says nothing about how well perception sees
it — for as long as the caller keeps it out of view, and is dropped as an ordinary miss once the
caller judges it clear (or it comes back into view unmatched). A track is *confirmed* after ``min_hits``
matches; a tentative one is dropped at its first miss, so one member's one-frame ghost never
becomes an object the planner avoids.

Heading for eq 7 (:meth:`Tracker.planning_motion`, docs/fidelity.md, Planning): a field turned
by a noisy velocity swings across the lane, so an object's velocity direction orients its field
only when the object moves faster than ``heading_speed_gate_mps`` *and* that direction has been
consistent (the mean resultant length of its recent unit vectors, an exponential average, at
least ``heading_consistency``); otherwise the field lies along the lane. The same consistency
decides what the planner predicts: the full velocity when consistent, else only its component
along the lane.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from sotif.planning.objects import FIELD_HEADING_SPEED_GATE_MPS, field_heading
from sotif.quantify.entropy import DEFAULT_THRESHOLDS, max_entropy, uncertainty_level
from sotif.quantify.nms import box_iou
from sotif.quantify.scores import DEFAULT_SCORE, risk_score
from sotif.quantify.types import EnsembleObjects


@dataclass(frozen=True)
class TrackerConfig:
    iou_threshold: float = 0.2
    class_alpha: float = 0.3          # EMA weight of a new class vector
    entropy_rise_alpha: float = 0.6   # EMA weight when the new risk score is higher
    entropy_fall_alpha: float = 0.1   # ... and when it is lower
    velocity_alpha: float = 0.5
    # Added to E* per missed frame, capped at C·ln 2. In nats: another score's growth is this times
    # its maximum over C·ln 2, so that a coasting track reaches the maximum after as many frames.
    miss_entropy_growth: float = 0.25
    max_misses: int = 12
    min_hits: int = 3                  # a track is confirmed (planned around) after this many matches
    thresholds: tuple[float, float] = DEFAULT_THRESHOLDS
    # Above this speed a consistent velocity turns an object's field (eq 7): faster than a person
    # runs, so that pedestrians' fields always lie along the lane. m/s.
    heading_speed_gate_mps: float = FIELD_HEADING_SPEED_GATE_MPS
    heading_consistency: float = 0.9   # mean resultant length of the recent velocity directions
    heading_alpha: float = 0.2         # EMA weight of a new direction (≈ 11 steps to reach 0.9)

    def __post_init__(self) -> None:
        for name in ("iou_threshold", "class_alpha", "entropy_rise_alpha", "entropy_fall_alpha", "velocity_alpha",
                     "heading_consistency"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1]")
        if not 0.0 < self.heading_alpha <= 1.0:
            raise ValueError("heading_alpha must lie in (0, 1]")
        if not self.heading_speed_gate_mps >= 0.0:
            raise ValueError("heading_speed_gate_mps must be >= 0")
        if self.max_misses < 0 or self.miss_entropy_growth < 0 or self.min_hits < 1:
            raise ValueError("max_misses and miss_entropy_growth must be >= 0, min_hits >= 1")


@dataclass
class Track:
    id: int
    box: np.ndarray
    velocity: np.ndarray          # px/s of the four box coordinates
    probs: np.ndarray             # filtered class vector
    entropy: float                # the filtered risk score (``score``; E* by default)
    raw_entropy: float            # ... of the last matched object
    detected: int
    members: int
    born: float
    updated: float
    hits: int = 1
    misses: int = 0
    class_names: tuple[str, ...] = field(default=())
    thresholds: tuple[float, float] = DEFAULT_THRESHOLDS   # on the scale of ``score``
    confirmed: bool = False
    score: str = DEFAULT_SCORE    # the risk score ``entropy`` and the level are of
    box_std: np.ndarray = field(default_factory=lambda: np.zeros(4))   # the members' spread, px
    out_of_view: bool = False     # coasting because it is predicted outside the camera's view

    def lateral_sigma_m(self, range_m: float, focal: float) -> float:
        """σ of the object's lateral position (m) from the members' spread of its box centre
        column at ``range_m`` (pinhole, ``focal`` in px): the σ_y of d_req."""
        centre_px = float(np.hypot(self.box_std[0], self.box_std[2])) / 2
        return centre_px * max(float(range_m), 0.0) / focal

    @property
    def label(self) -> int:
        return int(self.probs.argmax())

    @property
    def class_name(self) -> str:
        label = self.label   # one argmax: the loop and its log ask for every track's class each step
        return self.class_names[label] if label < len(self.class_names) else str(label)

    @property
    def confidence(self) -> float:
        return float(self.probs.max())

    @property
    def level(self) -> int:
        return uncertainty_level(self.entropy, self.thresholds)

    def predicted_box(self, t: float) -> np.ndarray:
        return self.box + self.velocity * (t - self.updated)

    def record(self) -> dict:
        return {"id": self.id, "box": [round(float(v), 2) for v in self.box], "class": self.class_name,
                "confidence": round(self.confidence, 4), "entropy": round(self.entropy, 4),
                "raw_entropy": round(self.raw_entropy, 4), "level": self.level, "detected": self.detected,
                "members": self.members, "hits": self.hits, "misses": self.misses, "confirmed": self.confirmed,
                "born": round(self.born, 4), "score": self.score, "out_of_view": self.out_of_view}


class Tracker:
    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        self.tracks: list[Track] = []
        self._next_id = 1
        self._directions: dict[int, np.ndarray] = {}   # track id -> EMA of its velocity's unit vector
        # Ids of the confirmed tracks the last update dropped sooner than an established one would
        # be (matched fewer than max_misses times, so dropped after as many misses): as likely a
        # duplicate or a ghost as an object (module docstring).
        self.vanished: set[int] = set()

    def update(self, objects: EnsembleObjects | None, t: float, out_of_view: Collection[int] = ()) -> list[Track]:
        """One frame's objects (``None``: the frame was lost) → the live tracks. ``out_of_view``:
        ids of tracks predicted outside the camera's view and not yet clear (module docstring)."""
        c = self.config
        risk = None if objects is None else objects.risk   # computed once: every score is derived anew
        if objects is not None and any(tr.score != objects.score for tr in self.tracks):
            raise ValueError(f"tracks of one risk score cannot filter the {objects.score!r} score")
        if objects is None or len(objects) == 0 or not self.tracks:
            matches, unmatched_tracks = [], list(range(len(self.tracks)))
            unmatched_objects = list(range(len(objects))) if objects is not None else []
        else:
            matches = self._associate(objects.boxes, t)
            unmatched_tracks = sorted(set(range(len(self.tracks))) - {ti for ti, _ in matches})
            unmatched_objects = sorted(set(range(len(objects))) - {oi for _, oi in matches})
        for ti, oi in matches:
            self._correct(self.tracks[ti], objects, risk, oi, t)
        for ti in unmatched_tracks:
            self._coast(self.tracks[ti], self.tracks[ti].id in out_of_view)
        # A tentative track that misses is a one-off (often a member's ghost): drop it at once; a
        # confirmed one coasts in view for at most as many frames as it was matched.
        kept = [tr for tr in self.tracks
                if tr.misses <= (min(c.max_misses, tr.hits) if tr.confirmed else 0)
                or (tr.confirmed and tr.out_of_view)]
        kept_ids = {tr.id for tr in kept}
        self.vanished = {tr.id for tr in self.tracks
                         if tr.confirmed and tr.hits < c.max_misses and tr.id not in kept_ids}
        self.tracks = kept
        for oi in unmatched_objects:
            self.tracks.append(self._birth(objects, risk, oi, t))
        live = {tr.id for tr in self.tracks}
        self._directions = {k: v for k, v in self._directions.items() if k in live}
        return list(self.tracks)

    def _associate(self, boxes: np.ndarray, t: float) -> list[tuple[int, int]]:
        """(track index, object index) pairs: a matching cascade (DeepSORT's), the Hungarian on IoU
        with the predicted boxes, confirmed tracks by how recently they were matched (misses 0
        first), then tentative ones, each level on the objects the levels before left. In one
        Hungarian over all tracks a track that had coasted for frames, its box extrapolated onto a
        neighbour's object, or a duplicate's young track took the worker's detection from the
        worker's own track (demo run (a), docs/fidelity.md)."""
        c = self.config
        iou = box_iou(np.array([tr.predicted_box(t) for tr in self.tracks]), boxes)
        levels = sorted({tr.misses for tr in self.tracks if tr.confirmed})
        cascade = [[i for i, tr in enumerate(self.tracks) if tr.confirmed and tr.misses == m] for m in levels]
        cascade.append([i for i, tr in enumerate(self.tracks) if not tr.confirmed])
        free = list(range(len(boxes)))
        matches: list[tuple[int, int]] = []
        for level in cascade:
            if not level or not free:
                continue
            sub = iou[np.ix_(level, free)]
            rows, cols = linear_sum_assignment(-sub)
            good = sub[rows, cols] >= c.iou_threshold
            taken = [(level[r], free[k]) for r, k in zip(rows[good].tolist(), cols[good].tolist())]
            matches += taken
            free = [oi for oi in free if oi not in {o for _, o in taken}]
        return matches

    def planning_motion(self, track_id: int, vx: float, vy: float, lane_heading: float = 0.0):
        """``(heading, course, speed)`` for the planner from a track's road-frame velocity (m/s),
        updating the consistency of its direction (call once per step and track; see the module
        docstring). ``heading`` orients eq 7's field; ``course`` and ``speed`` predict it."""
        c = self.config
        speed = float(np.hypot(vx, vy))
        unit = np.array([vx, vy]) / speed if speed > 0 else np.zeros(2)
        mean = (1 - c.heading_alpha) * self._directions.get(track_id, np.zeros(2)) + c.heading_alpha * unit
        self._directions[track_id] = mean
        consistent = speed > 0 and float(np.hypot(*mean)) >= c.heading_consistency
        if not consistent:
            along = float(vx * np.cos(lane_heading) + vy * np.sin(lane_heading))
            return lane_heading, lane_heading if along >= 0 else lane_heading + np.pi, abs(along)
        direction = float(np.arctan2(mean[1], mean[0]))
        return field_heading(direction, speed, lane_heading, c.heading_speed_gate_mps), float(np.arctan2(vy, vx)), speed

    def _birth(self, objects: EnsembleObjects, risk: np.ndarray, i: int, t: float) -> Track:
        track = Track(self._next_id, objects.boxes[i].copy(), np.zeros(4), objects.probs[i].copy(),
                      float(risk[i]), float(risk[i]), int(objects.detected[i]), int(objects.members), t, t,
                      class_names=objects.class_names, thresholds=self.config.thresholds,
                      confirmed=self.config.min_hits <= 1, score=objects.score, box_std=objects.box_std[i].copy())
        self._next_id += 1
        return track

    def _correct(self, track: Track, objects: EnsembleObjects, risk: np.ndarray, i: int, t: float) -> None:
        c = self.config
        dt = t - track.updated
        box = objects.boxes[i]
        if dt > 0:
            track.velocity = (1 - c.velocity_alpha) * track.velocity + c.velocity_alpha * (box - track.box) / dt
        track.box = box.copy()
        track.box_std = objects.box_std[i].copy()
        track.probs = (1 - c.class_alpha) * track.probs + c.class_alpha * objects.probs[i]
        new = float(risk[i])
        alpha = c.entropy_rise_alpha if new > track.entropy else c.entropy_fall_alpha
        track.entropy = (1 - alpha) * track.entropy + alpha * new
        track.raw_entropy = new
        track.detected = int(objects.detected[i])
        track.updated = t
        track.hits += 1
        track.misses = 0
        track.out_of_view = False
        track.confirmed = track.confirmed or track.hits >= c.min_hits

    def _coast(self, track: Track, out_of_view: bool) -> None:
        track.misses += 1
        track.out_of_view = out_of_view
        if out_of_view:
            return   # left the view: its score says what perception last saw of it
        classes = len(track.probs)
        maximum = risk_score(track.score).maximum(classes)
        # Grow towards the maximum but never lower an E* that the eq 4 penalty already put above it.
        # One factor, exactly 1 for E* and the mutual information: their growth is the configured one to the bit.
        growth = self.config.miss_entropy_growth * (maximum / max_entropy(classes))
        grown = min(track.entropy + growth, maximum)
        track.entropy = max(track.entropy, grown)

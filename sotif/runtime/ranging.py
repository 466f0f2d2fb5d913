"""Monocular ranging of tracks and their motion on the road.

The flat-ground pinhole model is the renderer's own camera (:class:`sotif.synth.camera.Camera`):
the bottom edge of a box touches the road, so its pixel row gives the range and its column the
lateral offset. Positions are filtered per track over time, which also gives the object's velocity
for the planner's prediction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from sotif.runtime.tracking import Track


@dataclass(frozen=True)
class RangingConfig:
    camera_ahead_of_cg_m: float = 0.0   # where the camera sits on the vehicle, along its x axis
    max_range_m: float = 120.0          # boxes touching the road beyond this are not ranged
    position_alpha: float = 0.5
    velocity_alpha: float = 0.15
    still_below_mps: float = 0.3        # slower than this counts as standing (its heading is noise)
    max_speed_mps: float = 40.0


@dataclass
class RangedTrack:
    track: Track
    x: float          # road frame position of the object's footprint (m)
    y: float
    vx: float         # road frame velocity (m/s)
    vy: float
    range_m: float    # ahead of the camera (m)
    lateral_m: float  # left of the camera axis (m)

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    @property
    def heading(self) -> float:
        return math.atan2(self.vy, self.vx) if self.speed > 0 else 0.0

    def record(self) -> dict:
        return {"id": self.track.id, "x": round(self.x, 3), "y": round(self.y, 3), "vx": round(self.vx, 3),
                "vy": round(self.vy, 3), "range": round(self.range_m, 3), "lateral": round(self.lateral_m, 3)}


@dataclass
class _State:
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    t: float = 0.0


@dataclass
class Ranger:
    camera: object                      # anything with box_ground_position(boxes) -> (range, lateral)
    config: RangingConfig = RangingConfig()
    _states: dict[int, _State] = field(default_factory=dict)

    def update(self, tracks: Sequence[Track], t: float, ego_x: float, ego_y: float, ego_heading: float,
               coasting: Sequence[Track] = ()) -> list[RangedTrack]:
        """Range the freshly matched ``tracks``; ``coasting`` tracks (missed this frame) move on
        their filtered velocity instead, since their predicted box says nothing new about range."""
        c = self.config
        out: list[RangedTrack] = []
        alive: set[int] = set()
        if tracks:
            boxes = np.array([tr.box for tr in tracks])
            rng, lat = self.camera.box_ground_position(boxes)
            cos_h, sin_h = math.cos(ego_heading), math.sin(ego_heading)
            for tr, r, l in zip(tracks, np.asarray(rng, float), np.asarray(lat, float)):
                if not (np.isfinite(r) and np.isfinite(l)) or r <= 0 or r > c.max_range_m:
                    continue
                ahead = r + c.camera_ahead_of_cg_m
                x = ego_x + ahead * cos_h - l * sin_h
                y = ego_y + ahead * sin_h + l * cos_h
                state = self._measure(tr.id, x, y, t)
                alive.add(tr.id)
                out.append(self._ranged(tr, state, float(r), float(l)))
        for tr in coasting:
            state = self._states.get(tr.id)
            if state is None:
                continue
            dt = t - state.t
            state.x, state.y, state.t = state.x + state.vx * dt, state.y + state.vy * dt, t
            alive.add(tr.id)
            dx, dy = state.x - ego_x, state.y - ego_y
            cos_h, sin_h = math.cos(ego_heading), math.sin(ego_heading)
            out.append(self._ranged(tr, state, dx * cos_h + dy * sin_h - c.camera_ahead_of_cg_m,
                                    -dx * sin_h + dy * cos_h))
        for dead in set(self._states) - alive:
            del self._states[dead]
        return out

    def _measure(self, track_id: int, x: float, y: float, t: float) -> _State:
        c = self.config
        state = self._states.get(track_id)
        if state is None:
            state = self._states[track_id] = _State(x, y, t=t)
            return state
        dt = t - state.t
        fx = (1 - c.position_alpha) * (state.x + state.vx * dt) + c.position_alpha * x
        fy = (1 - c.position_alpha) * (state.y + state.vy * dt) + c.position_alpha * y
        if dt > 0:
            state.vx = (1 - c.velocity_alpha) * state.vx + c.velocity_alpha * (fx - state.x) / dt
            state.vy = (1 - c.velocity_alpha) * state.vy + c.velocity_alpha * (fy - state.y) / dt
            speed = math.hypot(state.vx, state.vy)
            if speed > c.max_speed_mps:
                state.vx, state.vy = state.vx * c.max_speed_mps / speed, state.vy * c.max_speed_mps / speed
        state.x, state.y, state.t = fx, fy, t
        return state

    def _ranged(self, track: Track, state: _State, range_m: float, lateral_m: float) -> RangedTrack:
        still = math.hypot(state.vx, state.vy) < self.config.still_below_mps
        return RangedTrack(track, state.x, state.y, 0.0 if still else state.vx, 0.0 if still else state.vy,
                           range_m, lateral_m)

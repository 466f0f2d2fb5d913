"""Monocular ranging of tracks and their motion on the road.

The flat-ground pinhole model is the renderer's own camera (:class:`sotif.synth.camera.Camera`):
the bottom edge of a box touches the road, so its pixel row gives the range and its column the
lateral offset. A one-pixel error in the bottom edge moves the range by range²/(f·h), over a metre
at 30 m for a 320 px camera, so each track's road position and velocity come from a
constant-velocity Kalman filter whose measurement noise grows with range that way; the velocity
feeds the planner's prediction and the time to collision.

Both rules below are for *traffic*, tracks left of road-frame Y ``traffic_left_of`` (the ego
lane's left line in the loop), which the planner's occupancy of the adjacent lane needs beside and
behind the vehicle. Applied to the worker being passed, the prediction's growing covariance read as
a clearance shortfall along the plan (docs/fidelity.md).

A box cut by the image's side or bottom border does not show the object's footprint: its bottom
edge and centre column move with the cut, not with the object (an oncoming car leaving the view
"slowed" from 15 to 9 m/s and drifted 1.4 m towards the ego lane). Such a box leaves the track's
filter on its prediction, as a missed frame does, once the filter has a measurement to predict from.

A track whose predicted position has left the camera's view (:meth:`Ranger.out_of_view`: beside or
behind the camera, outside its horizontal field of view) is not evidence that the object is gone:
the tracker keeps it and ranging predicts it (constant velocity, the covariance growing with the
unmodelled acceleration) until it is certainly clear — its nearest plausible position, 2σ towards
the ego, more than ``coast_behind_m`` behind the ego's centre, the farthest behind which traffic
still occupies the adjacent lane (:mod:`sotif.planning.occupancy`) — or ``max_coast_s`` after it was
last seen, when that growth (½·σ_a·t², 6.75 m at 3 s) has made the prediction as wide as the
distance it is judged by.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

import numpy as np

from sotif.errors import InputError
from sotif.planning.occupancy import OCCUPIED_DISTANCE_M
from sotif.runtime.tracking import Track
from sotif.scenario.geometry import from_ego, to_ego


@dataclass(frozen=True)
class RangingConfig:
    camera_ahead_of_cg_m: float = 0.0   # where the camera sits on the vehicle, along its x axis
    max_range_m: float = 120.0          # boxes touching the road beyond this are not ranged
    pixel_sigma: float = 1.0            # bottom-edge / centre error of a box, px
    min_sigma_m: float = 0.1
    accel_sigma: float = 1.5            # process noise: unmodelled acceleration, m/s²
    # A new track's velocity prior around 0, m/s: this, or half the class's top speed where that is
    # more (a car: 20 m/s). 3 m/s alone, meant for pedestrians, held an oncoming car at 50 m to a
    # few m/s for most of a second, and PUADM took the adjacent lane for free (docs/fidelity.md).
    initial_speed_sigma: float = 3.0
    still_below_mps: float = 0.3        # slower than this counts as standing (its heading is noise)
    # The fastest each class plausibly moves: monocular range noise and identity switches can
    # make a filtered velocity absurd (a pedestrian "closing" at 9 m/s), which would fake a TTC.
    max_speed_mps: tuple[tuple[str, float], ...] = (
        ("person", 3.0), ("rider", 10.0), ("bike", 10.0), ("motor", 30.0), ("traffic_cone", 0.5),
        ("traffic_sign", 0.5), ("traffic_light", 0.5))
    default_max_speed_mps: float = 40.0
    # A track out of the camera's view is kept until its nearest plausible position (2σ) is this far
    # behind the ego's centre, or this long after it was last seen (module docstring).
    coast_behind_m: float = OCCUPIED_DISTANCE_M
    max_coast_s: float = 3.0
    border_px: float = 1.0              # a box this close to the side or bottom border is cut by it

    def __post_init__(self) -> None:
        # A zero noise makes the Kalman filter trust one pixel row; NaN fails every comparison.
        for name in ("max_range_m", "pixel_sigma", "min_sigma_m", "accel_sigma", "initial_speed_sigma",
                     "default_max_speed_mps", "coast_behind_m", "max_coast_s"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.still_below_mps >= 0:
            raise InputError(f"still_below_mps must be >= 0, got {self.still_below_mps}")
        if not self.border_px >= 0:
            raise InputError(f"border_px must be >= 0, got {self.border_px}")
        if not all(speed > 0 for _, speed in self.max_speed_mps):
            raise InputError("every max_speed_mps entry must be > 0")

    def max_speed(self, class_name: str) -> float:
        """The fastest an object of ``class_name`` plausibly moves, m/s."""
        return dict(self.max_speed_mps).get(class_name, self.default_max_speed_mps)

    def speed_prior_sigma(self, class_name: str) -> float:
        """σ of a new track's velocity around 0, m/s (see ``initial_speed_sigma``)."""
        return max(self.initial_speed_sigma, self.max_speed(class_name) / 2)


@dataclass
class RangedTrack:
    track: Track
    x: float          # road frame position of the object's footprint (m)
    y: float
    vx: float         # road frame velocity (m/s)
    vy: float
    range_m: float    # ahead of the camera (m)
    lateral_m: float  # left of the camera axis (m)
    covariance: np.ndarray | None = None   # of (x, y, vx, vy), the filter's

    @property
    def sigma_x(self) -> float:
        """Standard deviation of x, the filter's (m); 0 without a covariance."""
        return self._sigma(0)

    @property
    def sigma_y(self) -> float:
        return self._sigma(1)

    def _sigma(self, index: int) -> float:
        return 0.0 if self.covariance is None else math.sqrt(max(float(self.covariance[index, index]), 0.0))

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    @property
    def heading(self) -> float:
        return math.atan2(self.vy, self.vx) if self.speed > 0 else 0.0

    def record(self) -> dict:
        return {"id": self.track.id, "x": round(self.x, 3), "y": round(self.y, 3), "vx": round(self.vx, 3),
                "vy": round(self.vy, 3), "range": round(self.range_m, 3), "lateral": round(self.lateral_m, 3),
                "sigma_x": round(self.sigma_x, 3), "sigma_y": round(self.sigma_y, 3)}


@dataclass
class _Filter:
    mean: np.ndarray      # x, y, vx, vy (road frame)
    cov: np.ndarray
    t: float
    seen: float | None = None   # when a measurement last corrected it (default: ``t``)

    def __post_init__(self) -> None:
        if self.seen is None:
            self.seen = self.t

    def predicted(self, t: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """(mean, covariance) at ``t``, constant velocity; the filter itself is left as it is."""
        dt = t - self.t
        if dt <= 0:
            return self.mean, self.cov
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        g = np.array([[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]])
        return f @ self.mean, f @ self.cov @ f.T + (accel_sigma ** 2) * g @ g.T

    def predict(self, t: float, accel_sigma: float) -> None:
        if t > self.t:
            self.mean, self.cov = self.predicted(t, accel_sigma)
            self.t = t

    def correct(self, z: np.ndarray, r: np.ndarray) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        innovation = z - h @ self.mean
        s = h @ self.cov @ h.T + r
        gain = self.cov @ h.T @ np.linalg.inv(s)
        self.mean = self.mean + gain @ innovation
        self.cov = (np.eye(4) - gain @ h) @ self.cov
        self.seen = self.t


@dataclass
class Ranger:
    camera: object          # a Camera: box_ground_position, project, focal, mount_height, image_width
    config: RangingConfig = RangingConfig()
    traffic_left_of: float = -math.inf   # road-frame Y left of which a track is traffic (module docstring)
    _filters: dict[int, _Filter] = field(default_factory=dict)

    def out_of_view(self, t: float, ego_x: float, ego_y: float, ego_heading: float) -> set[int]:
        """Ids of the traffic tracks predicted at ``t`` outside the camera's view but not yet clear
        (module docstring): a miss of theirs is no evidence that they are gone, so the tracker
        keeps them (:meth:`~sotif.runtime.tracking.Tracker.update`). Outside the view is behind the
        camera or beside its horizontal field of view, judged on the footprint's predicted road point."""
        c = self.config
        out = set()
        for track_id, kf in self._filters.items():
            mean, cov = kf.predicted(t, c.accel_sigma)
            if mean[1] < self.traffic_left_of:
                continue
            ahead, _ = to_ego(float(mean[0]), float(mean[1]), ego_x, ego_y, ego_heading)
            # The nearest plausible position along the ego's axis: 2σ of the predicted one towards it.
            axis = np.array([math.cos(ego_heading), math.sin(ego_heading)])
            sigma = math.sqrt(max(float(axis @ cov[:2, :2] @ axis), 0.0))
            if ahead + 2 * sigma < -c.coast_behind_m or t - kf.seen > c.max_coast_s:
                continue
            if not self._seen_at(mean, ego_x, ego_y, ego_heading):
                out.add(track_id)
        return out

    def in_view(self, track_ids: Collection[int], t: float, ego_x: float, ego_y: float,
                ego_heading: float) -> set[int]:
        """Those of ``track_ids`` predicted at ``t`` inside the camera's view (as :meth:`out_of_view`
        judges it): for a track the tracker has just dropped, missed there, not gone from view."""
        return {i for i in track_ids if i in self._filters
                and self._seen_at(self._filters[i].predicted(t, self.config.accel_sigma)[0], ego_x, ego_y, ego_heading)}

    def _seen_at(self, mean: np.ndarray, ego_x: float, ego_y: float, ego_heading: float) -> bool:
        """Whether a road point (``mean``'s x, y) lies in front of the camera and within its
        horizontal field of view."""
        ahead, left = to_ego(float(mean[0]), float(mean[1]), ego_x, ego_y, ego_heading)
        (u, _), depth = self.camera.project(np.array([ahead - self.config.camera_ahead_of_cg_m, left, 0.0]))
        return bool(depth > 0 and 0.0 <= u <= self.camera.image_width)

    def update(self, tracks: Sequence[Track], t: float, ego_x: float, ego_y: float, ego_heading: float,
               coasting: Sequence[Track] = ()) -> list[RangedTrack]:
        """Range the freshly matched ``tracks``; ``coasting`` tracks (missed this frame) move on
        their filtered velocity instead, since their predicted box says nothing new about range, and
        so do matched tracks whose box the image border cuts (module docstring)."""
        c = self.config
        cut = {tr.id for tr in tracks if tr.id in self._filters and self._filters[tr.id].mean[1] >= self.traffic_left_of
               and self._cut(tr.box)}
        coasting = [*coasting, *(tr for tr in tracks if tr.id in cut)]
        tracks = [tr for tr in tracks if tr.id not in cut]
        cos_h, sin_h = math.cos(ego_heading), math.sin(ego_heading)
        rotation = np.array([[cos_h, -sin_h], [sin_h, cos_h]])
        out: list[RangedTrack] = []
        alive: set[int] = set()
        if tracks:
            rng, lat = self.camera.box_ground_position(np.array([tr.box for tr in tracks]))
            for tr, r, lateral in zip(tracks, np.asarray(rng, float), np.asarray(lat, float)):
                if not (np.isfinite(r) and np.isfinite(lateral)) or r <= 0 or r > c.max_range_m:
                    continue
                z = np.array(from_ego(r + c.camera_ahead_of_cg_m, lateral, ego_x, ego_y, ego_heading))
                sigma_r = max(c.min_sigma_m, r * r / (self.camera.focal * self.camera.mount_height) * c.pixel_sigma)
                sigma_l = max(c.min_sigma_m, math.hypot(r / self.camera.focal * c.pixel_sigma, lateral / r * sigma_r))
                noise = rotation @ np.diag([sigma_r ** 2, sigma_l ** 2]) @ rotation.T
                kf = self._filters.get(tr.id)
                if kf is None:
                    cov = np.zeros((4, 4))
                    cov[:2, :2] = noise
                    cov[2, 2] = cov[3, 3] = c.speed_prior_sigma(tr.class_name) ** 2
                    kf = self._filters[tr.id] = _Filter(np.array([z[0], z[1], 0.0, 0.0]), cov, t)
                else:
                    kf.predict(t, c.accel_sigma)
                    kf.correct(z, noise)
                alive.add(tr.id)
                out.append(self._ranged(tr, kf, float(r), float(lateral)))
        for tr in coasting:
            kf = self._filters.get(tr.id)
            if kf is None:
                continue
            kf.predict(t, c.accel_sigma)
            alive.add(tr.id)
            ahead, left = to_ego(kf.mean[0], kf.mean[1], ego_x, ego_y, ego_heading)
            out.append(self._ranged(tr, kf, float(ahead) - c.camera_ahead_of_cg_m, float(left)))
        for dead in set(self._filters) - alive:
            del self._filters[dead]
        return out

    def _cut(self, box: np.ndarray) -> bool:
        margin = self.config.border_px
        return bool(box[0] <= margin or box[2] >= self.camera.image_width - margin
                    or box[3] >= self.camera.image_height - margin)

    def _ranged(self, track: Track, kf: _Filter, range_m: float, lateral_m: float) -> RangedTrack:
        c = self.config
        x, y, vx, vy = (float(v) for v in kf.mean)
        speed = math.hypot(vx, vy)
        limit = c.max_speed(track.class_name)
        if speed > limit:
            vx, vy = vx * limit / speed, vy * limit / speed
        if speed < c.still_below_mps:
            vx = vy = 0.0
        return RangedTrack(track, x, y, vx, vy, range_m, lateral_m, kf.cov.copy())

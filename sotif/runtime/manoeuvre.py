"""The minimal-risk manoeuvre: a controlled stop inside the ego lane, then standstill with the brake held.

What the supervisor hands the vehicle to once it can no longer vouch for the chain (Section III's
minimal-risk state; ISO 21448's minimal-risk condition is its end). It is a plain control law, not
the MPC, so it does not lean on the part of the chain that may have failed:

- Where to stop laterally: the lateral position at the manoeuvre's start pulled inside the ego lane,
  the body ``lane_margin_m`` inside both of its lines (never straddling one), held from then on (a
  target that followed the vehicle let a manoeuvre begun while heading for a line drift over it:
  the law then only damped the heading), or the shoulder's centre where
  the road has a shoulder the body fits on with that margin. With an object in the way (ahead, and
  closer to the body's side than ``collision_margin_m``: the manoeuvre avoids collisions, the
  planner keeps d_req), the position inside that band farthest from it, so that a stop the brakes
  cannot make in time still passes it as wide as the lane allows. A steering law with gains scheduled
  on speed (``δ = −k_y(u)·(Y − Y_stop) − k_φ(u)·φ``, a second-order response of ``lateral_rate``
  rad/s at damping ``lateral_damping`` whatever the speed) brings it there, at the MPC's steering
  bounds and rates. While the body is not yet inside, the vehicle keeps rolling at
  ``min_steering_speed`` so that it can still steer, unless an object ahead calls for the stop.
- How hard to brake: ``comfortable_decel`` unless a collision would otherwise follow, i.e. unless
  that would not stop the body ``stop_gap_m`` before an object in the way (where the vehicle is,
  or where it steers to); then the deceleration that stops there, up to what the actuator gives
  (``-force_min / mass``). The force moves at the MPC's force rate. Objects in the way are
  remembered, at their last position, until the vehicle is past them: a worker close beside the
  vehicle leaves the camera's view before it has stopped.
- At standstill the vehicle is held: the wheels straight and the brake's reaction at once, the
  force that keeps the speed at zero over the next step and no more. A held brake is reactive: on
  the model's level road, with no creep torque, that force is (nearly) zero, while a fixed
  negative F_xT would push the model backwards within an integration step (the plant clips only
  the speed). So nothing creeps, forwards or back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sotif.errors import InputError
from sotif.planning.field import Road
from sotif.planning.mpc import MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.planner import PlanResult
from sotif.planning.vehicle import IPHI, IR, IU, IV, IX, IY, NX

STATUS_MANOEUVRE = "minimal_risk"   # a plan the manoeuvre made (``Plan.status``)


@dataclass(frozen=True)
class ManoeuvreConfig:
    comfortable_decel: float = 3.0      # m/s², a firm but ordinary stop
    stop_gap_m: float = 2.0             # body to an object in the way, at standstill
    collision_margin_m: float = 0.3     # an object closer to the body's side than this is in the way
    lane_margin_m: float = 0.15         # body inside the lane lines by at least this
    lateral_rate: float = 1.2           # rad/s, of the lateral response
    lateral_damping: float = 0.9
    min_steering_speed: float = 2.0     # m/s kept while the body is still outside the lane

    def __post_init__(self) -> None:
        for name in ("comfortable_decel", "lateral_rate", "lateral_damping", "min_steering_speed"):
            if not getattr(self, name) > 0:
                raise InputError(f"manoeuvre parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("stop_gap_m", "lane_margin_m", "collision_margin_m"):
            if not getattr(self, name) >= 0:
                raise InputError(f"manoeuvre parameter {name} must be >= 0, got {getattr(self, name)}")


class MinimalRiskManoeuvre:
    """The manoeuvre's control law; :meth:`start` with the command in force, then :meth:`step` each Δt."""

    def __init__(self, road: Road, problem: MPCProblem, config: ManoeuvreConfig = ManoeuvreConfig()):
        self.road = road
        self.problem = problem
        self.config = config
        params = problem.model.params
        self.half_length, self.half_width = params.length / 2, params.width / 2
        self.wheelbase = params.lf + params.lr
        self.max_decel = -problem.config.force_min / params.mass
        self._u_prev = np.zeros(2)
        self._seen: dict[int | None, PlanningObject] = {}
        self._y_target: float | None = None   # the lateral stop position, once chosen

    def start(self, command) -> None:
        self._u_prev = np.asarray(command, dtype=float).copy()
        self._seen = {}
        self._y_target = None

    def stop_band(self) -> tuple[float, float]:
        """(lowest, highest) Y of the CG that keeps the body inside the ego lane, margins included."""
        c, road = self.config, self.road
        inner = self.half_width + c.lane_margin_m
        low, high = road.lane_line(0) + inner, road.lane_line(1) - inner
        if road.shoulder >= 2 * inner:
            centre = road.right_edge + road.shoulder / 2
            return centre, centre
        if low > high:
            raise InputError(f"the vehicle ({2 * self.half_width:.2f} m) does not fit in a {road.lane_width} m lane "
                             f"with {c.lane_margin_m} m margins")
        return low, high

    def inside(self, state) -> bool:
        """Whether every corner of the body lies within the stop band's lines (the lane or the shoulder)."""
        low, high = self.stop_band()
        slack = self.config.lane_margin_m
        c, s = math.cos(state[IPHI]), math.sin(state[IPHI])
        ys = [state[IY] + a * s + b * c for a in (-self.half_length, self.half_length)
              for b in (-self.half_width, self.half_width)]
        return min(ys) >= low - self.half_width - slack - 1e-9 and max(ys) <= high + self.half_width + slack + 1e-9

    def _in_the_way(self, state, objects: Sequence[PlanningObject], y: float) -> list[PlanningObject]:
        """Objects ahead of the body's rear that the body would touch at ``y`` (within the collision margin)."""
        return [o for o in objects if o.x - state[IX] > -self.half_length
                and abs(o.y - y) - self.half_width < self.config.collision_margin_m]

    def _stop_position(self, state, objects: Sequence[PlanningObject], low: float, high: float) -> float:
        y = float(np.clip(state[IY] if self._y_target is None else self._y_target, low, high))
        if not self._in_the_way(state, objects, y) or low == high:
            return y
        band = np.linspace(low, high, 15)
        room = [min(abs(o.y - b) for o in self._in_the_way(state, objects, float(b))) if
                self._in_the_way(state, objects, float(b)) else np.inf for b in band]
        return float(band[int(np.argmax(room))])

    def _decel(self, state, objects: Sequence[PlanningObject], y_stop: float) -> float:
        """The deceleration to apply: comfortable, or what stops before the nearest object in the way
        where the vehicle is or where it steers to (it may not get there before the object)."""
        speed = float(state[IU])
        needed = 0.0
        here = self._in_the_way(state, objects, float(state[IY]))
        there = self._in_the_way(state, objects, y_stop)
        for obj in {id(o): o for o in here + there}.values():
            gap = obj.x - state[IX] - self.half_length - self.config.stop_gap_m
            needed = max(needed, self.max_decel if gap <= 0 else speed * speed / (2 * gap))
        return min(max(needed, self.config.comfortable_decel), self.max_decel)

    def step(self, state, objects: Sequence[PlanningObject] = ()) -> PlanResult:
        c, mpc = self.config, self.problem.config
        params = self.problem.model.params
        state = np.asarray(state, dtype=float)
        speed = float(state[IU])
        self._seen.update({o.track_id: o for o in objects})
        self._seen = {k: o for k, o in self._seen.items() if o.x - state[IX] > -self.half_length}
        remembered = list(self._seen.values())
        low, high = self.stop_band()
        y_stop = self._y_target = self._stop_position(state, remembered, low, high)
        inside = self.inside(state)
        decel = self._decel(state, remembered, y_stop)
        if speed <= 1e-3:
            # The brake's reaction: exactly what keeps the speed at 0 over the next step (eq 14's
            # u̇ = v·r + F/m), never a push; applied at once, a held brake has nothing to ramp.
            hold = -params.mass * (speed / self.problem.model.dt + state[IV] * state[IR])
            target = np.array([float(np.clip(hold, mpc.force_min, 0.0)), 0.0])
            self._u_prev[0] = target[0]
        else:
            force = -params.mass * decel
            if not inside and decel <= c.comfortable_decel and speed <= c.min_steering_speed:
                force = 0.0   # keep rolling until the body is back inside the lines
            u = max(speed, c.min_steering_speed)
            w, zeta = c.lateral_rate, c.lateral_damping
            k_y, k_phi = self.wheelbase * w * w / (u * u), 2 * zeta * w * self.wheelbase / u
            steer = -k_y * (state[IY] - y_stop) - k_phi * state[IPHI]
            target = np.array([force, float(np.clip(steer, -mpc.steer_max, mpc.steer_max))])
        rate = np.array([mpc.force_rate, mpc.steer_rate])
        command = self._u_prev + np.clip(target - self._u_prev, -rate, rate)
        command[0] = float(np.clip(command[0], mpc.force_min, mpc.force_max))
        self._u_prev = command
        return self._result(state, command)

    def _result(self, state: np.ndarray, command: np.ndarray) -> PlanResult:
        """The command, with the trajectory it leads to if held (what the next step's risk looks along)."""
        mpc, model = self.problem.config, self.problem.model
        states = np.empty((mpc.horizon + 1, NX))
        states[0] = state
        for k in range(mpc.horizon):
            nxt = np.asarray(model.discrete(states[k], command)).ravel()
            nxt[IU] = max(nxt[IU], 0.0)   # braking holds a vehicle at standstill, as the plant does
            states[k + 1] = nxt
        return PlanResult(F_xT=float(command[0]), delta_f=float(command[1]), status=STATUS_MANOEUVRE,
                          fallback_reason=None, predicted_states=states,
                          predicted_inputs=np.tile(command, (mpc.horizon, 1)), solve_ms=0.0, step_ms=0.0,
                          solver="minimal-risk manoeuvre", iterations=0, cost=math.nan)

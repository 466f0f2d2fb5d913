"""The minimal-risk manoeuvre: a controlled stop inside a lane, then standstill with the brake held.

What the supervisor hands the vehicle to once it can no longer vouch for the chain (Section III's
minimal-risk state; ISO 21448's minimal-risk condition is its end). It is a plain control law, not
the MPC, so it does not lean on the part of the chain that may have failed:

- Every object it has seen is judged where it will be: at constant velocity from when it was last
  seen, as the planner predicts it, with the risk's gate on noise-made motion
  (:meth:`~sotif.runtime.risk.PredictedObject.position`), remembered until it falls behind the
  rear (a worker close beside the vehicle leaves the camera's view before it is passed), unless
  the loop says to forget it (a young track the tracker dropped outside the view). A person
  (any object d_req is kept from as a vulnerable road user, :func:`~sotif.planning.clearance.seen_as`)
  ahead of the front may besides step towards the path at ``vru_lateral_speed`` from when it was
  last seen: its reach across, ``v·(age + t)``, is taken off its gap to the body while the front
  has not reached it (RSS's lateral bound for a pedestrian; its track's sideways velocity, noise
  at first, would clear the risk's velocity gate only once it is in the way).
- Where to stop laterally: a position across the ego lane's band, the body ``lane_margin_m`` inside
  both of its lines (never straddling one), or the shoulder's centre where the road has a shoulder
  the body fits on with that margin; or across the band of a lane the body already reaches into
  when the manoeuvre starts (a lane change the planner began, finished rather than undone). While
  braking, the steering follows the cubic path that ends at that position with the heading along
  the lane where the brake's stop ends (the path's curvature within PATH_CURVATURE_SHARE of the
  steering bound's, the wheels straight again by the stop), so that the body comes to rest
  straight, not yawed across a line; while rolling, a law with gains scheduled on speed
  (``δ = −k_y(u)·(Y − Y_stop) − k_φ(u)·φ``, a second-order response of ``lateral_rate`` rad/s at
  damping ``lateral_damping``). Both at the MPC's steering bounds and rates.
- How hard to brake: ``comfortable_decel`` unless a collision would otherwise follow, i.e. unless
  that stop would not keep the body ``collision_margin_m`` beside and ``stop_gap_m`` behind every
  predicted object; then the weakest service-brake step (up to ``-force_min / mass``) that does,
  and the planner's emergency brake (``-emergency_force_min / mass``, at its own rate) exactly
  where none does. Each brake's stop and the steering response are simulated over the stop itself
  for every candidate position; :meth:`MinimalRiskManoeuvre._choose` gives the order of the
  choice. While the stop from where it is would not rest ``lane_margin_m`` inside the lines, the
  vehicle keeps rolling below ``min_steering_speed`` so that it can still steer, where no object
  ahead lies beside the way.
- At standstill the vehicle is held: the wheels straight and the brake's reaction at once, the
  force that keeps the speed at zero over the next step and no more. A held brake is reactive: on
  the model's level road, with no creep torque, that force is (nearly) zero, while a fixed
  negative F_xT would push the model backwards within an integration step (the plant clips only
  the speed). So nothing creeps, forwards or back.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

from sotif.errors import InputError
from sotif.planning.clearance import VULNERABLE_CLASSES, body_half_size, seen_as
from sotif.planning.field import Road
from sotif.planning.mpc import MPCProblem
from sotif.planning.planner import PlanResult
from sotif.planning.vehicle import IPHI, IR, IU, IV, IX, IY, NX
from sotif.runtime.risk import PredictedObject, RiskConfig
from sotif.scenario.record import MANOEUVRE_STATUS

BRAKE_STEPS = 8            # service-brake decelerations judged, comfortable to the bound, evenly
LATERAL_CANDIDATES = 9     # stop positions judged across each band
JUDGE_STRIDE = 3           # steps between the samples a stop is judged at
PATH_CURVATURE_SHARE = 0.8  # of the steering bound's curvature, the most a stop's path asks for


@dataclass(frozen=True)
class ManoeuvreConfig:
    comfortable_decel: float = 3.0      # m/s², a firm but ordinary stop
    stop_gap_m: float = 2.0             # body to an object in the way, at standstill
    collision_margin_m: float = 0.3     # an object closer to the body's side than this is in the way
    clear_side_m: float = 1.0           # a stop position farther than this beside an object's path is no better
    lane_margin_m: float = 0.15         # body inside the lane lines by at least this
    lateral_rate: float = 1.2           # rad/s, of the lateral response
    lateral_damping: float = 0.9
    min_steering_speed: float = 2.0     # m/s kept while the body is still outside the lane
    # A person ahead may step sideways into the path at up to this speed, whatever its track's
    # velocity says (docs/fidelity.md, "The manoeuvre and a person who may step in").
    vru_lateral_speed: float = 0.5

    def __post_init__(self) -> None:
        for name in ("comfortable_decel", "lateral_rate", "lateral_damping", "min_steering_speed"):
            if not getattr(self, name) > 0:
                raise InputError(f"manoeuvre parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("stop_gap_m", "lane_margin_m", "collision_margin_m", "clear_side_m", "vru_lateral_speed"):
            if not getattr(self, name) >= 0:
                raise InputError(f"manoeuvre parameter {name} must be >= 0, got {getattr(self, name)}")


class MinimalRiskManoeuvre:
    """The manoeuvre's control law; :meth:`start` with the command in force, then :meth:`step` each Δt."""

    def __init__(self, road: Road, problem: MPCProblem, config: ManoeuvreConfig = ManoeuvreConfig(),
                 velocity_sigmas: float = RiskConfig().velocity_sigmas):
        self.road = road
        self.problem = problem
        self.config = config
        self.velocity_sigmas = velocity_sigmas   # the risk's gate on noise-made motion (PredictedObject.speed)
        params = problem.model.params
        self.half_length, self.half_width = params.length / 2, params.width / 2
        self.wheelbase = params.lf + params.lr
        self.mass, self.dt = params.mass, problem.model.dt
        self.service_decel, self.emergency_decel = problem.brake_decel(False), problem.brake_decel(True)
        if config.comfortable_decel > self.service_decel:
            raise InputError(f"manoeuvre parameter comfortable_decel ({config.comfortable_decel} m/s²) exceeds the "
                             f"service brake's {self.service_decel:.2f} m/s²")
        # The brakes the manoeuvre chooses from, weakest first: comfortable, service-brake steps up
        # to its bound, then the emergency brake (the planner's, at its own rate).
        self.decels = np.append(np.linspace(config.comfortable_decel, self.service_decel, BRAKE_STEPS),
                                self.emergency_decel)
        self._u_prev = np.zeros(2)
        self._seen: dict[int | None, tuple[PredictedObject, int]] = {}
        self._step = 0
        self._lanes: list[tuple[float, float]] | None = None   # the bands it may stop in, once chosen
        self._y_target: float | None = None   # the lateral stop position, once chosen
        self._emergency = False

    def start(self, command) -> None:
        self._u_prev = np.asarray(command, dtype=float).copy()
        self._seen = {}
        self._step = 0
        self._lanes = None
        self._y_target = None
        self._emergency = False

    def _band(self, lane: int) -> tuple[float, float]:
        inner = self.half_width + self.config.lane_margin_m
        return self.road.lane_line(lane) + inner, self.road.lane_line(lane + 1) - inner

    def stop_band(self) -> tuple[float, float]:
        """(lowest, highest) Y of the CG that keeps the body inside the ego lane, margins included
        (the shoulder's centre where the road has a shoulder the body fits on)."""
        c, road = self.config, self.road
        inner = self.half_width + c.lane_margin_m
        low, high = self._band(0)
        if road.shoulder >= 2 * inner:
            centre = road.right_edge + road.shoulder / 2
            return centre, centre
        if low > high:
            raise InputError(f"the vehicle ({2 * self.half_width:.2f} m) does not fit in a {road.lane_width} m lane "
                             f"with {c.lane_margin_m} m margins")
        return low, high

    def _bands(self, state) -> list[tuple[float, float]]:
        """Where the body may come to rest: the ego lane's band (or the shoulder's centre), and the
        band of every other lane the body already reaches into when the manoeuvre starts (a lane
        change the planner began: the manoeuvre never starts one)."""
        bands = [self.stop_band()]
        ys = self.problem.model.params.corner_ys(state)
        for lane in range(1, self.road.lanes):
            if max(ys) > self.road.lane_line(lane) and min(ys) < self.road.lane_line(lane + 1):
                bands.append(self._band(lane))
        return bands

    def _profiles(self, state) -> tuple[np.ndarray, np.ndarray]:
        """Each brake's stop from now (rows: :attr:`decels`): the X travelled and the speed at each
        step, the force built up from the command in force at that brake's rate."""
        mpc = self.problem.config
        speed = float(state[IU])
        steps = math.ceil(speed / self.decels[0] / self.dt
                          + abs(self.mass * self.decels[0] + self._u_prev[0]) / mpc.force_rate) + 2
        target = -self.mass * self.decels
        rate = np.where(self.decels > self.service_decel, mpc.emergency_force_rate, mpc.force_rate)
        # Each step the force moves towards the brake's by at most its rate, then the speed by it
        # (never below 0: a braking vehicle stops) and the position by the speed before.
        k = np.arange(1, steps)
        ramp = rate[:, None] * k
        force = self._u_prev[0] + np.clip((target - self._u_prev[0])[:, None], -ramp, ramp)
        us = np.empty((len(self.decels), steps))
        us[:, 0] = speed
        us[:, 1:] = np.maximum(speed + np.cumsum(force / self.mass * self.dt, axis=1), 0.0)
        xs = np.zeros_like(us)
        xs[:, 1:] = np.cumsum(us[:, :-1] * self.dt, axis=1)
        return xs, us

    def _steer(self, y, phi, speed, y_stop, decel):
        """The steering law (arrays broadcast), at the MPC's steering bound.

        Braking at ``decel``: along the cubic path that reaches ``y_stop`` with the heading along
        the lane where the stop ends, ``u²/(2·decel)`` ahead (``z(x) = e + φx + a x² + b x³`` with
        ``z(s) = z'(s) = 0``: ``a = −(3e + 2φs)/s²``, ``b = (2e + φs)/s³``), so that the body comes
        to rest straight. Its curvature is linear in x, largest at the ends (``−(6e + 4φs)/s²``
        and ``(6e + 2φs)/s²``); where reaching ``y_stop`` would need more than
        PATH_CURVATURE_SHARE of the steering bound's, the path ends as near it as that allows, and
        where the heading alone is more than that can take out, the steering takes it out at the
        bound; and it stays within what its rate can undo in the stop's remaining time
        ``u/decel``, so that the wheels are straight when the vehicle comes to rest. Rolling
        (``decel`` 0): gains scheduled on speed for a second-order lateral response
        of ``lateral_rate`` rad/s at damping ``lateral_damping``."""
        c, mpc = self.config, self.problem.config
        u = np.maximum(speed, c.min_steering_speed)
        w = c.lateral_rate
        k_y, k_phi = self.wheelbase * w * w / (u * u), 2 * c.lateral_damping * w * self.wheelbase / u
        rolling = -k_y * (y - y_stop) - k_phi * phi
        s = np.maximum(np.maximum(speed, 0.0) ** 2 / (2 * np.maximum(decel, 1e-9)), 1e-3)
        bound = PATH_CURVATURE_SHARE * math.tan(mpc.steer_max) / self.wheelbase * s * s   # curvature · s²
        low = np.maximum(-bound - 4 * phi * s, -bound - 2 * phi * s) / 6
        high = np.minimum(bound - 4 * phi * s, bound - 2 * phi * s) / 6
        e = np.clip(y - y_stop, low, np.maximum(low, high))
        path = np.where(low <= high, np.arctan(-self.wheelbase * (6 * e + 4 * phi * s) / (s * s)),
                        -np.sign(phi) * mpc.steer_max)
        # The wheels straight by the time the stop ends, at the steering's rate: the held brake
        # straightens them, and what still steers at standstill only turns the body where it stands.
        straight_by = np.minimum(mpc.steer_max, mpc.steer_rate / self.dt * np.maximum(speed, 0.0)
                                 / np.maximum(decel, 1e-9))
        path = np.clip(path, -straight_by, straight_by)
        return np.clip(np.where(decel > 0, path, rolling), -mpc.steer_max, mpc.steer_max)

    def _paths(self, state, ys: np.ndarray, us: np.ndarray, strides: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Y of the CG and the body's half extent across the road at each sample (positions × brakes
        × samples) as the steering law steers towards each position ``ys`` along each brake's speed
        profile ``us`` (sampled ``strides`` steps apart): a kinematic single-track model with the
        steering at its rate limit."""
        mpc = self.problem.config
        shape = (len(ys), us.shape[0])
        y = np.full(shape, float(state[IY]))
        phi = np.full(shape, float(state[IPHI]))
        delta = np.full(shape, float(self._u_prev[1]))
        Y, extent = np.empty(shape + (us.shape[1],)), np.empty(shape + (us.shape[1],))
        for k in range(us.shape[1]):
            Y[:, :, k] = y
            extent[:, :, k] = self.half_length * np.abs(np.sin(phi)) + self.half_width * np.abs(np.cos(phi))
            if k == len(strides):
                break
            u, n = us[None, :, k], strides[k]
            steer = self._steer(y, phi, u, ys[:, None], self.decels[None, :])
            delta = delta + np.clip(steer - delta, -n * mpc.steer_rate, n * mpc.steer_rate)
            y = y + u * np.sin(phi) * n * self.dt
            phi = phi + u * np.tan(delta) / self.wheelbase * n * self.dt
        return Y, extent

    def _choose(self, state, objects: Sequence[tuple[PredictedObject, float]]) -> tuple[float, int, bool, bool]:
        """The lateral stop position, the brake (index into :attr:`decels`) of the manoeuvre,
        whether it may roll on to get inside the lines, and whether that stop from here rests
        ``lane_margin_m`` inside them.

        Every candidate position (across each band) is judged with every brake: the body follows
        the brake's stop along the road and the steering law across it (:meth:`_paths`, the
        steering at its rate limit and the body's heading included), against every object at its
        predicted position (:meth:`PredictedObject.position`, from when it was last seen) at the
        same time, while the vehicle still moves. A pair is clear when its stop keeps the body
        ``collision_margin_m`` beside every object (beside where a person ahead of the front can
        have stepped by then, ``vru_lateral_speed``) and ``stop_gap_m`` behind it. The choice among
        (position, brake) pairs, in order: one clear of everything (else the
        emergency brake at the position it passes widest); the body crossing a line of its lane it
        starts inside of the least (0.05 m steps); a body at rest ``lane_margin_m`` inside both
        lines, or as near that as it gets (0.05 m steps); the weakest
        brake; the ego lane (or shoulder) over a lane the body was already entering at the start,
        then the lane already chosen; farther from
        the objects' predicted paths; the nearest to the position held so far (to the vehicle's, at
        the start), so that the target moves only for a reason."""
        c = self.config
        xs, us = self._profiles(state)
        # Judged every JUDGE_STRIDE steps (0.1 s: the vehicle moves at most 1.5 m between two
        # samples, less than the body's length, so nothing slips through; the per-step cost stays
        # a few milliseconds), the last step kept.
        keep = np.unique(np.append(np.arange(0, xs.shape[1], JUDGE_STRIDE), xs.shape[1] - 1))
        xs, us = xs[:, keep], us[:, keep]
        t = keep * self.dt
        moving = us > 1e-3
        candidates = [(float(y), rank, low, high) for rank, (low, high) in enumerate(self._lanes)
                      for y in (np.linspace(low, high, LATERAL_CANDIDATES) if high > low else [low])]
        ys, lows, highs = (np.array([cand[i] for cand in candidates]) for i in (0, 2, 3))
        y0 = float(state[IY])
        lateral, extent = self._paths(state, ys, us, np.diff(keep))             # (positions, brakes, steps)
        ego_x = float(state[IX]) + xs
        clear = np.ones((len(ys), len(self.decels)), dtype=bool)
        side = np.full((len(ys), len(self.decels)), np.inf)   # the least body-to-body gap across
        # Rolling on at ``min_steering_speed`` to get inside the lines is the one motion the stops
        # do not cover: a position allows it only with no object ahead within its reach beside
        # the way there (beside the vehicle's position or the target, or between the two).
        reach = self.half_length + c.stop_gap_m + c.min_steering_speed * t[-1]
        free = np.ones(len(ys), dtype=bool)
        for item, age in objects:
            half_len, half_wid = body_half_size(item.object.class_name, item.object.level)
            ox, oy = item.position(age + t, self.velocity_sigmas)
            along = ox[None, :] - ego_x                                    # (brakes, steps)
            # From the object's body reaching the front's stop gap to it falling behind the rear.
            window = moving & (along > -(self.half_length + half_len)) & \
                (along < self.half_length + half_len + c.stop_gap_m)
            across = np.abs(oy[None, None, :] - lateral) - extent - half_wid   # (positions, brakes, steps)
            if seen_as(item.object.class_name, item.object.level) in VULNERABLE_CLASSES:
                # A person ahead of the front may step towards the path at vru_lateral_speed from
                # when it was last seen: its track's lateral velocity is too noisy to clear the
                # risk's gate before it is in the way.
                step_in = np.where(along > self.half_length, c.vru_lateral_speed * (age + t)[None, :], 0.0)
                across = across - step_in[None]
            clear &= ~(window[None] & (across < c.collision_margin_m)).any(axis=2)
            side = np.minimum(side, np.where(window[None], across, np.inf).min(axis=2))
            ahead = oy[(ox - state[IX] > -(self.half_length + half_len)) & (ox - state[IX] < reach + half_len)]
            near = c.collision_margin_m + self.half_width + half_wid
            free &= ~((np.abs(ahead - y0) < near)[None, :] | (np.abs(ahead[None, :] - ys[:, None]) < near)
                      | ((ahead - y0)[None, :] * (ahead[None, :] - ys[:, None]) < 0)).any(axis=1)
        # Every (position, brake) pair: the body's sides against the lines of the position's lane.
        # A line it starts inside of it should not cross: how far it would (in 0.05 m steps) ranks
        # right after a collision, so that where a crossing can no longer be avoided (a manoeuvre
        # begun heading for the line) the brake that keeps it smallest is taken. At rest the body
        # should be lane_margin_m inside both lines (to within a 0.05 m step), else as near that as
        # it gets: a stop that cannot rest inside should at least rest the least across (a body
        # still outside may swing on first as its heading carries it, and may roll on to get inside
        # where that is free).
        right_line = (lows - self.half_width - c.lane_margin_m)[:, None, None]
        left_line = (highs + self.half_width + c.lane_margin_m)[:, None, None]
        top, bottom = lateral + extent, lateral - extent
        over = np.maximum(np.where(top[..., :1] <= left_line, top - left_line, 0.0).max(axis=2),
                          np.where(bottom[..., :1] >= right_line, right_line - bottom, 0.0).max(axis=2)).clip(0.0)
        short = np.floor(np.maximum(np.maximum(top[..., -1] - left_line[..., 0], right_line[..., 0] - bottom[..., -1])
                                    + c.lane_margin_m, 0.0) / 0.05)
        settles = short == 0
        short = np.where(free[:, None] & (np.arange(len(self.decels)) == 0)[None, :], 0.0, short)
        # Away from the objects' predicted paths: the side gap the comfortable stop would pass them
        # at, in 0.1 m steps up to ``clear_side_m`` (wider is no better; the steps keep noise in the
        # tracks from moving the target every step).
        away = np.floor(np.minimum(side[:, :1], c.clear_side_m) * 10 + 1e-9)
        held = y0 if self._y_target is None else self._y_target
        shape = clear.shape
        brakes = np.broadcast_to(np.arange(shape[1])[None, :], shape)
        # The ego lane (or shoulder) first when the manoeuvre starts; then the band already chosen:
        # a stop once placed in a lane is not moved across a line again once the way is clear.
        lane = np.array([cand[1] for cand in candidates])
        if self._y_target is not None:
            lane = np.where((lows <= self._y_target + 1e-9) & (self._y_target <= highs + 1e-9), 0, 1)
        rank = np.broadcast_to(lane[:, None], shape)
        # With no pair clear of every object, a collision: the emergency brake where it passes widest.
        hit = ~clear & ~((~clear.any()) & (brakes == shape[1] - 1))
        widest = np.where(clear.any(), 0.0, -side)
        order = np.lexsort([np.broadcast_to(np.abs(ys - held)[:, None], shape).ravel(),
                            np.broadcast_to(-away, shape).ravel(), rank.ravel(), brakes.ravel(),
                            short.ravel(), np.ceil(over / 0.05 - 1e-9).ravel(),
                            widest.ravel(), hit.ravel()])
        i, b = np.unravel_index(order[0], shape)
        return float(ys[i]), int(b), bool(free[i]), bool(settles[i, b])

    def step(self, state, objects: Sequence[PredictedObject] = (), forget: Collection[int] = ()) -> PlanResult:
        """One Δt's command from ``state``; ``objects`` as seen this step; ``forget``: ids of tracks
        no longer to be remembered (the loop's: a young track the tracker dropped outside the
        camera's view, :meth:`~sotif.runtime.loop.OnlineLoop.step`)."""
        c, mpc = self.config, self.problem.config
        params = self.problem.model.params
        state = np.asarray(state, dtype=float)
        speed = float(state[IU])
        if self._lanes is None:
            self._lanes = self._bands(state)
        self._step += 1
        self._seen.update({o.object.track_id: (o, self._step) for o in objects})
        # Remembered until passed, moving on as predicted: a worker close beside the vehicle leaves
        # the camera's view before it is passed. Not what the caller says to forget.
        self._seen = {key: (o, k) for key, (o, k) in self._seen.items()
                      if key not in forget
                      and o.position((self._step - k) * self.dt, self.velocity_sigmas)[0] - state[IX]
                      > -self.half_length}
        remembered = [(o, (self._step - k) * self.dt) for o, k in self._seen.values()]
        y_stop, brake, may_roll, settles = self._choose(state, remembered)
        self._y_target = y_stop
        decel = float(self.decels[brake])
        self._emergency = self._emergency or decel > self.service_decel
        if speed <= 1e-3:
            # The brake's reaction: exactly what keeps the speed at 0 over the next step (eq 14's
            # u̇ = v·r + F/m), never a push; applied at once, a held brake has nothing to ramp.
            hold = -params.mass * (speed / self.problem.model.dt + state[IV] * state[IR])
            target = np.array([float(np.clip(hold, mpc.force_min, 0.0)), 0.0])
            self._u_prev[0] = target[0]
        else:
            force = -params.mass * decel
            if not settles and may_roll and brake == 0 and speed <= c.min_steering_speed:
                force = 0.0   # keep rolling until the stop from here rests inside the lines
            steer = self._steer(state[IY], state[IPHI], speed, y_stop, -force / self.mass)
            target = np.array([force, float(steer)])
        # The emergency brake builds up at its own rate; once used, its force is eased off at the
        # service rate (as the planner's bounds do), not dropped to the service brake's in a step.
        rate = np.array([mpc.emergency_force_rate if decel > self.service_decel else mpc.force_rate, mpc.steer_rate])
        command = self._u_prev + np.clip(target - self._u_prev, -rate, rate)
        command[0] = float(np.clip(command[0], mpc.emergency_force_min if self._emergency else mpc.force_min,
                                   mpc.force_max))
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
        return PlanResult(F_xT=float(command[0]), delta_f=float(command[1]), status=MANOEUVRE_STATUS,
                          fallback_reason=None, predicted_states=states,
                          predicted_inputs=np.tile(command, (mpc.horizon, 1)), solve_ms=0.0, step_ms=0.0,
                          solver="minimal-risk manoeuvre", iterations=0, cost=math.nan)

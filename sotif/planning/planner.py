"""The planners: MPC-YOLO (the baseline, field from the class) and PUADM (class and uncertainty level).

Both are one :class:`Planner` on the same eq-20 problem. They differ in how an object's field is
sized (eqs 8-11 with or without the level) and in what PUADM holds besides (docs/fidelity.md,
Planning, "d_req in the MPC"): each object in or right of the ego lane is passed on the left with
its d_req kept while the two overlap along the road, the ego body stays on the road and inside
its lane while the adjacent lane is occupied, and an object that cannot be passed that way is
stopped before, inside the lane. The baseline stays the paper's: its field alone.
``Planner.step`` is the loop's API: it never raises.
Whatever goes wrong (bad input at run time, solver failure, the time budget exceeded) yields the
documented fallback, *brake in lane*, with the reason in the result:

- F_xT ramps to ``-m·decel`` and δ_f steers the heading back along the road (``δ = -k_φ·φ``), each
  moved from the previous command no faster than the MPC's Δu bounds, so the vehicle slows down
  holding its lateral position (it does not steer across lanes towards a lane centre).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sotif.errors import InputError
from sotif.planning.clearance import ClearanceConfig, body_half_size, required_clearance
from sotif.planning.field import Road, predicted_position
from sotif.planning.mpc import MPCProblem, ObjectConstraint, make_solver
from sotif.planning.objects import PlanningObject
from sotif.planning.occupancy import occupies, occupies_between
from sotif.planning.vehicle import IPHI, IU, IX, IY, NU, NX, EgoState, VehicleModel

PLANNERS = ("baseline", "puadm")
STATUS_OK = "ok"
STATUS_FALLBACK = "fallback"
CLEARANCE_TOLERANCE_M = 0.01    # a plan within this of every d_req keeps it (the slack is ~0)
HEADING_ALLOWANCE_M = 0.1       # room for the ego body's yaw when it passes at its corridor's edge
OCCUPANCY_PAD_S = 0.2           # the lane counts as occupied this much earlier and longer than predicted


@dataclass(frozen=True)
class FallbackConfig:
    """Brake in lane: deceleration (m/s²) and the heading gain k_φ of the steering law."""

    decel: float = 4.0
    heading_gain: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.decel) and self.decel > 0 and math.isfinite(self.heading_gain)
                and self.heading_gain >= 0):
            raise InputError("fallback deceleration must be > 0 and heading gain >= 0")


@dataclass(frozen=True)
class PlanResult:
    """One planning step: the command to apply now, the plan behind it, and how it was obtained.

    ``cost_terms`` splits eq 20's value at the returned plan (tracking, field, road, heading,
    input, rate); with ``constraint_activity`` (the fraction of u/Δu bounds the plan touches) and
    ``status`` it is the planner's contribution to a planning-risk signal E_pl.
    """

    F_xT: float
    delta_f: float
    status: str                        # "ok" or "fallback"
    fallback_reason: str | None
    predicted_states: np.ndarray       # (N_p + 1, 6), starting at the current state
    predicted_inputs: np.ndarray       # (N_p, 2), inputs held after N_c
    solve_ms: float                    # the solver call, wall time
    step_ms: float                     # the whole step, what the time budget is checked against
    solver: str
    iterations: int
    cost: float
    cost_terms: dict[str, float] = field(default_factory=dict)
    active_constraints: int = 0
    constraint_activity: float = 0.0
    dropped_objects: int = 0
    solve_cpu_ms: float = 0.0          # the solver call, CPU time of this thread (no preemption)
    clearance_ok: bool = True          # the plan keeps every evaded object's d_req (slack ≈ 0)
    stopping: bool = False             # PUADM stops before an object whose d_req it cannot keep
    required_clearance_m: float | None = None   # the largest d_req among the objects it evades
    emergency: bool = False            # the stop needs the emergency brake (MPCConfig.emergency_force_min)
    # The adjacent lane is occupied and PUADM cannot pass an object with its d_req inside its own
    # lane, and its stop for it is due (the stop profile brakes now): the supervisor hands over.
    cannot_pass: bool = False

    @property
    def command(self) -> np.ndarray:
        return np.array([self.F_xT, self.delta_f])

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


class Planner:
    """An MPC planner with a step API for a closed loop.

    ``uncertainty_aware`` selects PUADM (True) or MPC-YOLO (False); ``solver`` is ``"realtime"``
    or ``"reference"``. Planners may share one :class:`MPCProblem` (its CasADi functions are built
    once); each keeps its own warm start. ``time_budget_s=None`` disables the budget check (for
    offline comparisons that must not depend on machine load).
    """

    def __init__(self, uncertainty_aware: bool, solver: str = "realtime", road: Road | None = None,
                 problem: MPCProblem | None = None, target_speed: float = 15.0, lane: int = 0,
                 time_budget_s: float | None = 0.033, fallback: FallbackConfig | None = None,
                 clearance: ClearanceConfig | None = None):
        self.uncertainty_aware = bool(uncertainty_aware)
        self.name = "puadm" if self.uncertainty_aware else "baseline"
        self.road = road or Road()
        self.problem = problem or MPCProblem(VehicleModel())
        self.solver = make_solver(solver, self.problem)
        if not (math.isfinite(target_speed) and target_speed >= 0):
            raise InputError(f"target speed must be >= 0 m/s, got {target_speed!r}")
        self.target_speed = float(target_speed)
        if not (isinstance(lane, int) and 0 <= lane < self.road.lanes):
            raise InputError(f"lane must be an index in [0, {self.road.lanes}), got {lane!r}")
        self.lane = lane
        if time_budget_s is not None and not (math.isfinite(time_budget_s) and time_budget_s > 0):
            raise InputError(f"time budget must be > 0 s, got {time_budget_s!r}")
        self.time_budget_s = time_budget_s
        self.fallback = fallback or FallbackConfig()
        self.clearance = clearance or ClearanceConfig()
        self.reset()

    def reset(self, u_prev=(0.0, 0.0)) -> None:
        """Start over: no warm start, ``u_prev`` as the input applied before the first step."""
        self._u_prev = np.asarray(u_prev, dtype=float).copy()
        self._z: np.ndarray | None = None
        self._plan_x: np.ndarray | None = None     # the last plan's predicted X, for the overlap
        self._stopping_for: dict = {}                # track id -> (stop point X, emergency)
        self.solver.reset()

    def prepare(self, object_counts: Sequence[int] = (0, 1)) -> None:
        """Build the solver functions for these object counts now rather than in the first steps."""
        for n in object_counts:
            self.solver.prepare(min(int(n), self.problem.config.max_objects))

    def step(self, ego_state, objects: Sequence[PlanningObject], target_speed: float | None = None,
             time_budget_s: float | None = None) -> PlanResult:
        """Plan from ``ego_state`` (an :class:`EgoState` or ``[u, v, r, φ, X, Y]``) around ``objects``.

        ``target_speed`` (m/s) overrides the planner's reference speed for this step, so that a
        supervisor can degrade the speed; ``time_budget_s`` overrides its time budget for this step
        (fault injection). Never raises: see the module docstring for the fallback.
        """
        budget_s = self.time_budget_s if time_budget_s is None else time_budget_s
        start = time.perf_counter()
        try:
            x0, objects, speed = self._checked(ego_state, objects, target_speed)
        except (InputError, TypeError, ValueError) as exc:
            return self._fallback(None, f"invalid input: {exc}", start, 0.0)
        problem = self.problem
        try:
            kept, _ = problem.nearest(objects, x0[IX], x0[IY])
            self.solver.prepare(len(kept))  # compile outside the timed region (once per count)
            start = time.perf_counter()
            held = self._hold(x0, kept, speed, objects)
            rows, dropped = problem.object_rows(objects, self.uncertainty_aware, x0[IX], x0[IY], held.constraints)
            p = problem.parameters(x0, self._u_prev, self.road.lane_centre(self.lane), held.speed, self.road,
                                   rows, held.corridor, held.emergency)
            guess = self._guess()
            solve_start, solve_cpu = time.perf_counter(), time.thread_time()
            out = self.solver.solve(len(rows), p, guess, self._u_prev, held.emergency)
            solve_ms = (time.perf_counter() - solve_start) * 1e3
            solve_cpu_ms = (time.thread_time() - solve_cpu) * 1e3
            if not out.ok:
                return self._fallback(x0, out.message, start, solve_ms, out.iterations)
            states, residuals = problem.functions(len(rows)).rollout(out.z, p)
        except Exception as exc:  # noqa: BLE001 - the loop must never see a solver's exception
            return self._fallback(x0, f"solver error: {type(exc).__name__}: {exc}", start, 0.0)
        states = states.T
        residuals = residuals.ravel()
        if not (np.isfinite(states).all() and np.isfinite(residuals).all()):
            return self._fallback(x0, "non-finite plan", start, solve_ms, out.iterations)
        step_ms = (time.perf_counter() - start) * 1e3
        if budget_s is not None and step_ms > budget_s * 1e3:
            return self._fallback(x0, f"time budget exceeded ({step_ms:.2f} ms > {budget_s * 1e3:.2f} ms)",
                                  start, solve_ms, out.iterations)
        inputs = problem.inputs(out.z)
        active = self._active_constraints(out.z, held.emergency)
        self._z = out.z
        self._u_prev = inputs[0].copy()
        self._plan_x = states[:, IX].copy()
        terms = {name: float(residuals[sl] @ residuals[sl])
                 for name, sl in problem.residual_slices(len(rows)).items()}
        return PlanResult(
            F_xT=float(inputs[0, 0]), delta_f=float(inputs[0, 1]), status=STATUS_OK, fallback_reason=None,
            predicted_states=states, predicted_inputs=self._held(inputs), solve_ms=solve_ms,
            step_ms=(time.perf_counter() - start) * 1e3, solver=self.solver.name, iterations=out.iterations,
            cost=float(residuals @ residuals), cost_terms=terms, active_constraints=active,
            constraint_activity=active / problem.constraint_matrix.shape[0], dropped_objects=dropped,
            solve_cpu_ms=solve_cpu_ms, clearance_ok=self._keeps_clearance(states, held.evaded),
            stopping=held.stopping, required_clearance_m=held.required_clearance, emergency=held.emergency,
            cannot_pass=held.cannot_pass,
        )

    # ------------------------------------------------------------------------------ d_req
    def _hold(self, x0: np.ndarray, objects: Sequence[PlanningObject], speed: float,
              everything: Sequence[PlanningObject]) -> _Held:
        """What PUADM holds this step about ``objects`` (the problem's nearest, in its order).

        Lane occupancy is judged on ``everything`` the planner was given: a corridor bound costs no
        object row, and an oncoming car is often the farthest object when it matters most (it was
        dropped among the nearest ``max_objects`` in the closed loop, and PUADM evaded into it).

        Objects in or right of the ego lane are *evaded*: passed on the left with d_req, or, when
        the corridor leaves no room for that, stopped before and held behind (with a release margin
        once stopping, so that the choice does not flicker) until there is room. A stop the service
        brake can no longer make takes the emergency brake. Objects in the adjacent lane occupy it
        (:mod:`sotif.planning.occupancy`): at the stages it is occupied the corridor ends at the
        lane line, and an object is passed only if the lane is not occupied while the pass would
        take the ego out of its lane (:meth:`_pass_window`). The baseline holds nothing, but its
        d_req is reported all the same.
        """
        road, config = self.road, self.problem.config
        vehicle = self.problem.model.params
        half_l, half_w = vehicle.length / 2, vehicle.width / 2
        ego_x, ego_u = float(x0[IX]), float(x0[IU])
        ego_vx = ego_u * math.cos(float(x0[IPHI]))
        lane_left = road.lane_line(self.lane + 1)
        evaded = [(i, o) for i, o in enumerate(objects) if o.y < lane_left]
        d_req = {i: required_clearance(o.class_name, o.level, o.sigma_y, self.clearance) for i, o in evaded}
        largest = max(d_req.values()) if d_req else None
        if not self.uncertainty_aware:
            return _Held(None, None, speed, False, largest, [(o, d_req[i]) for i, o in evaded])
        traffic = [(o.x - ego_x, o.speed * math.cos(o.motion_heading))
                   for o in everything if lane_left <= o.y <= road.lane_line(self.lane + 2)]
        dt = self.problem.model.dt
        times = np.arange(1, config.horizon + 1) * dt
        plan_x = self._predicted_x(ego_x, ego_u, times)
        # The corridor keeps the body in its lane at every stage the adjacent lane is occupied
        # then, the ego where the last plan puts it (it may be braking), with OCCUPANCY_PAD_S
        # either side for the plan to change by.
        plan_vx = np.gradient(plan_x, dt) if plan_x.size > 1 else np.full(plan_x.shape, ego_vx)
        occupied = np.zeros(config.horizon, dtype=bool)
        for dx, vx in traffic:
            occupied |= occupies(dx + ego_x + vx * times - plan_x, vx, plan_vx)
        pad = round(OCCUPANCY_PAD_S / dt)
        # Dilated by the pad, the horizon's length kept ("same" returns the pad's where that is longer).
        occupied = np.convolve(occupied, np.ones(2 * pad + 1))[pad:pad + config.horizon] > 0
        corridor = (road.right_edge, np.where(occupied, lane_left, road.left_edge))
        lead = config.clearance_lead_s * ego_u
        constraints: list[ObjectConstraint | None] = [None] * len(objects)
        stops: dict = {}
        reference = np.full(config.horizon, speed)
        emergency = cannot_pass = False
        service, strongest = self.problem.brake_decel(False), self.problem.brake_decel(True)
        for i, obj in evaded:
            half_len, half_wid = body_half_size(obj.class_name, obj.level)
            clearance = half_wid + d_req[i]
            key = obj.track_id   # a class switch (case 2: cone to person) is the same object
            needed = self._widest_y(obj, ego_x, ego_u, half_len) + clearance + half_w   # the CG's Y to pass
            # How far the pass takes the CG left of where the body still fits in its lane, with the
            # yaw allowance that ``room`` asks for: without it a pass that needs the body exactly on
            # the line had its window start at the overlap, and a car that freed the lane 0.03 s
            # before that let PUADM set off, then stop too late (0.46 m of d_req 0.5 m, issue #11).
            over = needed + HEADING_ALLOWANCE_M - (lane_left - half_w)
            start, end = self._pass_window(obj, ego_x, ego_u, speed, half_len, lead, over)
            free = not any(occupies_between(dx, vx, ego_vx, max(start - OCCUPANCY_PAD_S, 0.0), end + OCCUPANCY_PAD_S)
                           for dx, vx in traffic)
            room = (road.left_edge if free else lane_left) - (needed + half_w + HEADING_ALLOWANCE_M)
            latched = self._stopping_for.get(key)
            if room < (config.release_margin_m if latched is not None else 0.0) or (
                    latched is not None and not self._can_swerve(x0, obj, half_len, clearance)):
                # Stop and hold: the ego front a stop gap behind where the object will be when the
                # ego stands (its motion credited for the shortest stop, the emergency brake's), a
                # point that never moves on once chosen (a walking object is not followed).
                along = obj.speed * math.cos(obj.motion_heading)
                point = obj.x + along * (ego_u / strongest if along > 0 else ego_u / config.stop_decel) \
                    - half_len - config.stop_gap
                stop_x, urgent = (point, False) if latched is None else (min(point, latched[0]), latched[1])
                gap = stop_x - ego_x - half_l
                urgent = urgent or self._stopping_distance(ego_u, service, config.force_rate) > gap
                # Too late even for the emergency brake: stop where it can. A stop row violated by
                # metres would have the plan yaw (cos φ shortens the way along the road) out of
                # the corridor; braking in lane is all that is left.
                reach = self._stopping_distance(ego_u, strongest, config.emergency_force_rate)
                stop_x, gap = max(stop_x, ego_x + half_l + reach), max(gap, reach)
                stops[key] = (stop_x, urgent)
                emergency = emergency or urgent
                # Only a stop that is due: further out the object may still make room.
                cannot_pass = cannot_pass or (not free and (urgent or gap <= ego_u ** 2 / (2 * config.stop_decel)))
                constraints[i] = ObjectConstraint(clearance, stop=True, stop_x=stop_x)
                # The speed of a stop that ends at the stop point, at stop_decel (or, in an
                # emergency, the emergency brake's deceleration).
                decel = strongest if urgent else config.stop_decel
                arrival = math.sqrt(2 * decel * max(gap, 0.0))
                reference = np.minimum(reference, np.maximum(arrival - decel * times, 0.0))
            else:
                # 1 while the bodies overlap along the road, fading to 0 over the pad behind the
                # object and over the lead ahead of it: a row that comes in as the ego nears, so
                # that it is over before it draws level (gate g asks for d_req less (1 - g)/g m).
                ox, _ = predicted_position(obj.x, obj.y, obj.motion_heading, obj.speed, times)
                ahead = ox - plan_x
                fade = np.where(ahead > 0, max(lead, config.overlap_pad), config.overlap_pad)
                overlap = np.clip(1.0 - (np.abs(ahead) - (half_l + half_len)) / fade, 0.0, 1.0)
                constraints[i] = ObjectConstraint(clearance, tuple(float(v) for v in overlap))
        self._stopping_for = {k: v for k, v in stops.items() if k is not None}
        if stops:   # a stop is made inside the lane (issue #11): the field must not push it over
            corridor = (road.right_edge, np.full(config.horizon, lane_left))
        return _Held(constraints, corridor, reference, bool(stops), largest, [(o, d_req[i]) for i, o in evaded],
                     emergency, cannot_pass)

    def _pass_window(self, obj: PlanningObject, ego_x: float, ego_u: float, target_speed: float, half_len: float,
                     lead: float, over: float) -> tuple[float, float]:
        """When a pass of ``obj`` that needs the CG ``over`` m left of where the body still fits in
        its lane would have the ego out of the lane, s from now: from where the rows' funnel asks
        for that (weight g = 1/(1 + over), a share 1 - g of the lead ahead of the overlap) to the end
        of the overlap plus the lead's time to get back, within the occupancy horizon; an ego not
        closing in on it by 1 m/s takes the whole horizon. The way out is timed at the faster of
        the current and the target speed, the way back at the current one: a pass speeds back up
        to the target, and timed at the speed of a stop being released the window began 0.4 s late
        and the car it had waited for was still beside the worker when it got there."""
        config = self.problem.config
        horizon_s = config.occupancy_horizon_s
        along = obj.speed * math.cos(obj.motion_heading)
        closing = ego_u - along
        if closing <= 1.0:
            return 0.0, horizon_s
        reach = self.problem.model.params.length / 2 + half_len
        enter = max(obj.x - ego_x - reach - lead * max(over, 0.0) / (1 + max(over, 0.0)), 0.0) \
            / (max(ego_u, target_speed) - along)
        leave = (obj.x - ego_x + reach) / closing + config.clearance_lead_s
        return min(enter, horizon_s), min(leave, horizon_s)

    def _can_swerve(self, x0: np.ndarray, obj: PlanningObject, half_len: float, clearance: float) -> bool:
        """Whether the ego, held behind ``obj``, has the way along the road to move over to its pass
        offset before it draws level. Two bounds, both needed: at full lock (radius wheelbase /
        δ_max) an S of two arcs takes 2·√(R·Δy − Δy²/4) for a shift Δy; and at speed u the steering
        rate ρ limits the curvature's growth to ρ/(L·u) per metre, so an S of four clothoids takes
        4·(Δy·L·u / 2ρ)^(1/3). Released closer, the rows would be met only in part: standing 1.5 m
        behind a worker it crept past with 0.86 m of 1.5 m, and released at 10.7 m/s 4.6 m behind
        one it passed with 0.46 m of 0.5 m (the geometric bound alone ignored the speed)."""
        params, config = self.problem.model.params, self.problem.config
        wheelbase = params.lf + params.lr
        radius = wheelbase / config.steer_max
        shift = min(max(obj.y + clearance + params.width / 2 - float(x0[IY]), 0.0), radius)
        rate = config.steer_rate / self.problem.model.dt
        speed = max(float(x0[IU]), 0.0)
        travel = max(2 * math.sqrt(radius * shift - shift ** 2 / 4),
                     4 * (shift * wheelbase * speed / (2 * rate)) ** (1 / 3))
        return obj.x - half_len - float(x0[IX]) - params.length / 2 >= travel

    def _stopping_distance(self, u: float, decel: float, rate: float) -> float:
        """How far the ego travels from ``u`` to a standstill braking at ``decel`` (m/s²), the force
        built up from the last command at ``rate`` (N per step): u²/2a plus u·t_r/2 for the build-up."""
        mass, dt = self.problem.model.params.mass, self.problem.model.dt
        build_up = max(mass * decel + float(self._u_prev[0]), 0.0) / rate * dt
        return u ** 2 / (2 * decel) + u * build_up / 2

    def _predicted_x(self, ego_x: float, ego_u: float, times: np.ndarray) -> np.ndarray:
        """The ego's X at each stage: the last plan shifted by a step, else at constant speed."""
        if self._plan_x is None:
            return ego_x + ego_u * times
        shifted = np.append(self._plan_x[2:], 2 * self._plan_x[-1] - self._plan_x[-2])
        return shifted + (ego_x - self._plan_x[1])

    def _widest_y(self, obj: PlanningObject, ego_x: float, ego_u: float, half_len: float) -> float:
        """The object's leftmost predicted Y while the ego (at its current speed) overlaps it along
        the road, predicted no further than the MPC's horizon (its lateral velocity is too noisy a
        guide beyond it; the decision is taken again at every step)."""
        reach = self.problem.model.params.length / 2 + half_len
        closing = ego_u - obj.speed * math.cos(obj.motion_heading)
        if closing <= 0:
            return obj.y
        horizon_s = self.problem.config.horizon * self.problem.model.dt
        t_in, t_out = (np.clip((obj.x - ego_x + sign * reach) / closing, 0.0, horizon_s) for sign in (-1, 1))
        lateral = obj.speed * math.sin(obj.motion_heading)
        return obj.y + max(lateral * t_in, lateral * t_out)

    def _keeps_clearance(self, states: np.ndarray, evaded: Sequence[tuple[PlanningObject, float]]) -> bool:
        """Whether the predicted plan keeps every evaded object's d_req while it overlaps it along
        the road: the lateral gap between the bodies, in the ego's frame (as the summaries measure)."""
        vehicle = self.problem.model.params
        half_l, half_w = vehicle.length / 2, vehicle.width / 2
        times = np.arange(states.shape[0]) * self.problem.model.dt
        for obj, d_req in evaded:
            half_len, half_wid = body_half_size(obj.class_name, obj.level)
            ox, oy = predicted_position(obj.x, obj.y, obj.motion_heading, obj.speed, times)
            c, s = np.cos(states[:, IPHI]), np.sin(states[:, IPHI])
            dx, dy = ox - states[:, IX], oy - states[:, IY]
            along, across = dx * c + dy * s, -dx * s + dy * c
            overlapping = np.abs(along) <= half_l + half_len
            if np.any(np.abs(across[overlapping]) - half_w - half_wid < d_req - CLEARANCE_TOLERANCE_M):
                return False
        return True

    # ------------------------------------------------------------------------------- helpers
    def _checked(self, ego_state, objects, target_speed):
        x0 = ego_state.as_array() if isinstance(ego_state, EgoState) else EgoState.from_array(ego_state).as_array()
        if not np.isfinite(x0).all():
            raise InputError(f"ego state is not finite: {x0.tolist()}")
        objects = list(objects)
        for obj in objects:
            if not isinstance(obj, PlanningObject):
                raise InputError(f"objects must be PlanningObject, got {type(obj).__name__}")
        speed = self.target_speed if target_speed is None else float(target_speed)
        if not (math.isfinite(speed) and speed >= 0):
            raise InputError(f"target speed must be >= 0 m/s, got {target_speed!r}")
        return x0, objects, speed

    def _guess(self) -> np.ndarray:
        """The last plan shifted by one step (its final input repeated), or the last input held."""
        if self._z is None:
            return np.tile(self._u_prev, self.problem.config.control_horizon) / self.problem.scale
        return np.concatenate([self._z[NU:], self._z[-NU:]])

    def _held(self, inputs: np.ndarray) -> np.ndarray:
        n_p, n_c = self.problem.config.horizon, self.problem.config.control_horizon
        return inputs[np.minimum(np.arange(n_p), n_c - 1)]

    def _active_constraints(self, z: np.ndarray, emergency: bool, tol: float = 1e-5) -> int:
        """How many u and Δu bounds (relative to the input applied before this plan) ``z`` touches."""
        lz, uz, lr, ur = self.problem.bounds(self._u_prev, emergency)
        value = self.problem.constraint_matrix @ z
        lower = np.concatenate([lz, lr])
        upper = np.concatenate([uz, ur])
        return int(np.count_nonzero((value <= lower + tol) | (value >= upper - tol)))

    def _fallback(self, x0, reason: str, start: float, solve_ms: float, iterations: int = 0) -> PlanResult:
        cfg, mpc = self.fallback, self.problem.config
        model = self.problem.model
        phi = 0.0 if x0 is None else x0[IPHI]
        target = np.array([-model.params.mass * cfg.decel,
                           float(np.clip(-cfg.heading_gain * phi, -mpc.steer_max, mpc.steer_max))])
        rate = np.array([mpc.force_rate, mpc.steer_rate])
        command = self._u_prev + np.clip(target - self._u_prev, -rate, rate)
        self._u_prev = command
        self._z = None
        self._plan_x = None
        self.solver.reset()
        states = np.full((mpc.horizon + 1, NX), np.nan)
        if x0 is not None:
            states[0] = x0
            for k in range(mpc.horizon):
                states[k + 1] = np.asarray(model.discrete(states[k], command)).ravel()
        return PlanResult(
            F_xT=float(command[0]), delta_f=float(command[1]), status=STATUS_FALLBACK, fallback_reason=reason,
            predicted_states=states, predicted_inputs=np.tile(command, (mpc.horizon, 1)), solve_ms=solve_ms,
            step_ms=(time.perf_counter() - start) * 1e3, solver=self.solver.name, iterations=iterations,
            cost=math.nan, clearance_ok=False,
        )


@dataclass(frozen=True)
class _Held:
    """One step's constraints (aligned with the problem's nearest objects; ``None`` for the
    baseline), the corridor for the ego body's Y (right, left), the reference speed (per stage or
    one), whether PUADM stops, the largest d_req, each evaded object with its d_req, whether
    the stop takes the emergency brake, and whether it cannot pass for the occupied adjacent lane."""

    constraints: list | None
    corridor: tuple | None              # (right, left per stage)
    speed: float | np.ndarray
    stopping: bool
    required_clearance: float | None
    evaded: list
    emergency: bool = False
    cannot_pass: bool = False


def make_planner(kind: str, solver: str = "realtime", **kwargs) -> Planner:
    """``"baseline"`` (MPC-YOLO) or ``"puadm"``; keyword arguments go to :class:`Planner`."""
    if kind not in PLANNERS:
        raise InputError(f"unknown planner {kind!r} (expected one of {', '.join(PLANNERS)})")
    return Planner(uncertainty_aware=(kind == "puadm"), solver=solver, **kwargs)

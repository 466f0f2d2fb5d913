"""Risk aggregation and the degradation policy of the self-surveillance loop (paper Section III).

Inherent risk R_i combines the algorithms' own uncertainty: perception E_pe (the tracks' filtered
risk score, E* by default, normalised by the score's maximum: C·ln 2 for E*), prediction E_pr and
planning E_pl (each in [0, 1]; the planner reports E_pl from solver failure, fallback and
constraint activity). External risk R_e is the collision risk of the scene along the vehicle's own
plan (:func:`plan_clearance_risk`): the MPC's predicted trajectory against every tracked object's
constant-velocity prediction grown by its 3σ position spread, the smallest predicted clearance
compared with that object's required clearance d_req, weighted by how soon it comes; and the
potential-field value at the ego position. A plan that evades with d_req carries no external risk,
however fast the object is approached. Aggregation:

    R_i = 1 − (1 − E_pe)(1 − E_pr)(1 − E_pl)          noisy-or: any one source can make it high
    R_e = max(R_clearance, w_f · PF_rel)               the worst of the two views of the scene
    R   = 1 − (1 − R_i)(1 − R_e)

Policy (states and the reason of every transition are logged):
    nominal       R < elevated             PUADM at the route's target speed
    degraded      elevated ≤ R < too_high  a lower reference speed (× ``degraded_speed_factor``) and
                                           larger fields: every object is planned one eq-5 level
                                           higher (``degraded_level_raise``), so PUADM sizes its
                                           field (eqs 8-11) as for a more uncertain object
    minimal_risk  R ≥ too_high with R_e ≥ elevated, repeated faults, the vehicle no longer under
                  command, or the planner cannot pass an object with its d_req (PUADM's
                  ``PlanResult.cannot_pass``: the corridor the occupied adjacent lane leaves is too
                  narrow and the object is within the plan's braking distance): the minimal-risk
                  manoeuvre (:mod:`sotif.runtime.manoeuvre`), a controlled stop inside the ego lane

The chain's own uncertainty (R_i: an uncertain object, one failed solve) is what the degraded
state is for: PUADM's uncertainty-aware fields and a lower speed are the paper's answer to it, so
R_i alone never calls for the manoeuvre; the scene must be dangerous along the plan too (R_e), or
faults must repeat (a planner fallback is a fault, so repeated failed solves do). A planner that
reports it cannot pass with d_req has given up the driving task's goal (pass keeping d_req) where
it stands: what is left is a stop, and the manoeuvre's stop is the one that is held and never
straddles a line, whatever the risk numbers say at that moment.
    minimal_risk_condition  the manoeuvre's end: standstill (speed ≤ ``standstill_mps``), brake held

The target speed follows a state's change at ``speed_ramp_mps2``, not in a step: a step would drive
the MPC onto its force bounds, and E_pl (from the bounds a plan leans on) would then hold the
state it was meant to leave, or call back the one just left.

Hysteresis: degraded returns to nominal only after ``calm_steps`` consecutive steps (30 steps =
0.99 s at Table II's Δt) with R below ``elevated − recover_margin``. The minimal-risk manoeuvre and
condition are never left within a run: the supervisor entered them because it could no longer
vouch for the chain's output (or the vehicle left its command), and nothing inside the run can
re-establish that trust; re-engaging is the operator's act, which a new run models (it starts
nominal).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sotif.planning.clearance import ClearanceConfig, required_clearance
from sotif.planning.field import predicted_position
from sotif.planning.objects import PlanningObject
from sotif.planning.vehicle import IPHI, IU, IX, IY

NOMINAL, DEGRADED, MINIMAL_RISK = "nominal", "degraded", "minimal_risk"
MINIMAL_RISK_CONDITION = "minimal_risk_condition"
MANOEUVRING = (MINIMAL_RISK, MINIMAL_RISK_CONDITION)   # the states whose commands the manoeuvre gives


@dataclass(frozen=True)
class RiskConfig:
    elevated: float = 0.55
    too_high: float = 0.85
    recover_margin: float = 0.1           # degraded → nominal needs R < elevated − this ...
    calm_steps: int = 30                  # ... for this many consecutive steps
    degraded_speed_factor: float = 0.6
    speed_ramp_mps2: float = 1.5          # the target speed moves to a new state's at this rate
    degraded_level_raise: int = 1         # degraded plans every object this many eq-5 levels higher
    # The plan is a commitment only over the MPC's horizon (N_p·Δt = 0.99 s by default): beyond it
    # the planner keeps re-planning, d_req included, and a held plan end would read as a shortfall
    # every time the evasion has not finished inside the horizon (docs/fidelity.md, Supervisor).
    lookahead_s: float = 1.0              # the plan (its end held beyond the MPC's horizon), this far
    plan_warn_s: float = 1.0              # a clearance shortfall this far ahead weighs 0 ...
    plan_critical_s: float = 0.4          # ... and fully from here on
    extent_sigmas: float = 3.0            # an object's extent: this many σ of its predicted position
    velocity_sigmas: float = 2.0          # an object moves in the prediction only this far above its σ_v
    field_weight: float = 0.5             # inside an object's zone is a warning sign, not a collision
    fault_window_steps: int = 30
    faults_for_minimal_risk: int = 10
    standstill_mps: float = 0.05          # the manoeuvre has reached the minimal-risk condition

    def __post_init__(self) -> None:
        if not 0.0 < self.elevated < self.too_high <= 1.0:
            raise ValueError("risk thresholds need 0 < elevated < too_high <= 1")
        if not 0.0 <= self.recover_margin < self.elevated:
            raise ValueError(f"recover_margin must lie in [0, elevated), got {self.recover_margin}")
        if not 0.0 <= self.plan_critical_s < self.plan_warn_s:
            raise ValueError("plan horizon weights need 0 <= plan_critical_s < plan_warn_s")
        if not self.lookahead_s > 0:
            raise ValueError(f"lookahead_s must be > 0, got {self.lookahead_s}")
        if self.calm_steps < 1 or self.fault_window_steps < 1 or self.faults_for_minimal_risk < 1:
            raise ValueError("step counts must be >= 1")
        # Degraded must mean slower and not smaller fields; no extent or field weight would blind R_e.
        if not 0.0 <= self.degraded_speed_factor < 1.0:
            raise ValueError(f"degraded_speed_factor must lie in [0, 1), got {self.degraded_speed_factor}")
        if self.degraded_level_raise not in (0, 1, 2):
            raise ValueError(f"degraded_level_raise must be 0, 1 or 2, got {self.degraded_level_raise}")
        if not (self.extent_sigmas > 0 and self.field_weight > 0):
            raise ValueError("extent_sigmas and field_weight must be > 0")
        if not self.velocity_sigmas >= 0:
            raise ValueError(f"velocity_sigmas must be >= 0, got {self.velocity_sigmas}")
        if not self.speed_ramp_mps2 > 0:
            raise ValueError(f"speed_ramp_mps2 must be > 0, got {self.speed_ramp_mps2}")
        if not self.standstill_mps > 0:
            raise ValueError(f"standstill_mps must be > 0, got {self.standstill_mps}")


@dataclass
class RiskTerms:
    perception: float = 0.0   # E_pe, normalised
    prediction: float = 0.0   # E_pr
    planning: float = 0.0     # E_pl
    clearance: float = 0.0    # R_e from the plan's predicted clearance against d_req
    field: float = 0.0        # R_e from the potential field at the ego position

    @property
    def inherent(self) -> float:
        return _noisy_or([self.perception, self.prediction, self.planning])

    @property
    def external(self) -> float:
        return max(self.clearance, self.field)

    @property
    def overall(self) -> float:
        return _noisy_or([self.inherent, self.external])

    def record(self) -> dict:
        return {"inherent": round(self.inherent, 4), "external": round(self.external, 4),
                "overall": round(self.overall, 4),
                "terms": {k: round(getattr(self, k), 4)
                          for k in ("perception", "prediction", "planning", "clearance", "field")}}


def _noisy_or(values: Sequence[float]) -> float:
    return float(1.0 - np.prod([1.0 - min(max(v, 0.0), 1.0) for v in values]))


def perception_risk(scores: Sequence[float], maximum: float) -> float:
    """E_pe term: the most uncertain track's filtered risk score over the score's maximum
    (:meth:`sotif.quantify.scores.RiskScore.maximum`; C·ln 2 for E*), clipped to [0, 1]."""
    if not len(scores):
        return 0.0
    return float(min(max(scores) / maximum, 1.0))


@dataclass(frozen=True)
class PredictedObject:
    """A tracked object as the risk sees it: the planner's object and the covariance of its road-frame
    state (x, y, vx, vy) from ranging; ``None`` for an object without one (its extent is then 0)."""

    object: PlanningObject
    covariance: np.ndarray | None = None

    def speed(self, velocity_sigmas: float) -> float:
        """The speed it is predicted to move at: the planner's (its filtered mean), unless that is
        below ``velocity_sigmas`` σ of the filter's velocity along it: range noise makes a young or
        distant track "move" at metres per second, which is no evidence of motion."""
        obj = self.object
        if self.covariance is None:
            return obj.speed
        direction = np.array([math.cos(obj.motion_heading), math.sin(obj.motion_heading)])
        sigma_v = math.sqrt(max(float(direction @ np.asarray(self.covariance)[2:, 2:] @ direction), 0.0))
        return 0.0 if obj.speed < velocity_sigmas * sigma_v else obj.speed

    def position(self, t, velocity_sigmas: float):
        """(x, y) ``t`` seconds from now (arrays broadcast) at constant velocity, as the planner predicts."""
        return predicted_position(self.object.x, self.object.y, self.object.motion_heading,
                                  self.speed(velocity_sigmas), t)


@dataclass(frozen=True)
class PlanClearance:
    """The smallest predicted clearance along a plan and what it means (the logged ``/risk`` fields)."""

    risk: float = 0.0
    clearance_m: float | None = None      # ego body to the object's 3σ extent, m (negative: overlap)
    required_m: float | None = None       # that object's d_req
    time_s: float | None = None           # how far along the plan
    track_id: int | None = None

    def record(self) -> dict:
        def rounded(v):
            return None if v is None else round(v, 4)
        return {"min_clearance_m": rounded(self.clearance_m), "required_clearance_m": rounded(self.required_m),
                "clearance_time_s": rounded(self.time_s), "clearance_track": self.track_id}


def plan_clearance_risk(plan: np.ndarray, dt: float, objects: Sequence[PredictedObject], half_length: float,
                        half_width: float, config: RiskConfig = RiskConfig(),
                        clearance: ClearanceConfig | None = None) -> PlanClearance:
    """R_e along the plan. ``plan`` is the ego's predicted states (K, 6) from now, ``dt`` apart.

    Each object moves at constant velocity (:meth:`PredictedObject.position`: its filtered mean, as
    the planner predicts it, unless its speed is below ``velocity_sigmas`` σ of the filter's
    velocity along it); its
    extent along and across the ego's axes is ``extent_sigmas`` times the σ of its present position
    (P_pp). The velocity's spread is not grown into it: a young track's velocity prior (3 m/s) would
    make the extent cover the whole road for its first second (docs/fidelity.md, Supervisor).
    Per plan step the clearance is the gap between the ego's body rectangle and that extent (the
    lateral gap while they overlap along the ego's axis, as ``min_lateral_clearance_m`` measures a
    run; negative when they overlap). Its shortfall against d_req
    (:func:`sotif.planning.clearance.required_clearance` of the object's class and level; the σ term
    is left out since the extent already holds the spread), ``(d_req − c)/d_req`` clipped to [0, 1],
    is weighted by urgency, 1 up to ``plan_critical_s`` and falling linearly to 0 at ``plan_warn_s``.
    The risk is the largest weighted shortfall over objects and steps; the result names the object
    and step of the smallest clearance.

    The MPC's horizon (30 steps, 0.99 s) is shorter than a stop from speed takes, so the plan is
    looked along ``lookahead_s``: beyond its end the vehicle holds the plan's last lateral position
    and speed, along the road.
    """
    if not objects or not len(plan):
        return PlanClearance()
    clearance = clearance or ClearanceConfig()
    plan = extend_plan(plan, dt, config.lookahead_s)
    t = np.arange(len(plan)) * dt
    X, Y, phi = plan[:, IX], plan[:, IY], plan[:, IPHI]
    c, s = np.cos(phi), np.sin(phi)
    urgency = np.clip((config.plan_warn_s - t) / (config.plan_warn_s - config.plan_critical_s), 0.0, 1.0)
    # Every object at once: (objects, steps).
    x, y, heading, speed = (np.array(column)[:, None] for column in zip(*(
        (item.object.x, item.object.y, item.object.motion_heading, item.speed(config.velocity_sigmas))
        for item in objects)))
    ox, oy = predicted_position(x, y, heading, speed, t)
    dx, dy = ox - X, oy - Y
    along, across = dx * c + dy * s, -dx * s + dy * c
    p = np.array([np.zeros((2, 2)) if item.covariance is None else np.asarray(item.covariance, dtype=float)[:2, :2]
                  for item in objects])
    p00, p01, p11 = p[:, 0, 0, None], p[:, 0, 1, None], p[:, 1, 1, None]
    sigma_along = np.sqrt(np.maximum(c * c * p00 + 2 * c * s * p01 + s * s * p11, 0.0))
    sigma_across = np.sqrt(np.maximum(s * s * p00 - 2 * c * s * p01 + c * c * p11, 0.0))
    gap_along = np.abs(along) - half_length - config.extent_sigmas * sigma_along
    gap_across = np.abs(across) - half_width - config.extent_sigmas * sigma_across
    apart = (gap_along > 0) | (gap_across > 0)
    gaps = np.where(apart, np.hypot(np.maximum(gap_along, 0), np.maximum(gap_across, 0)),
                    np.maximum(gap_along, gap_across))
    d_req = np.array([required_clearance(item.object.class_name, item.object.level, config=clearance)
                      for item in objects])
    reached = np.clip((d_req[:, None] - gaps) / np.where(d_req > 0, d_req, 1.0)[:, None], 0.0, 1.0) * urgency
    risks = np.where(d_req > 0, reached.max(axis=1), 0.0)
    closest = np.argmin(gaps, axis=1)
    best = PlanClearance()
    for i, item in enumerate(objects):
        risk, gap = float(risks[i]), gaps[i, closest[i]]
        if best.clearance_m is None or risk > best.risk or (risk == best.risk and gap < best.clearance_m):
            best = PlanClearance(risk, float(gap), float(d_req[i]), float(t[closest[i]]), item.object.track_id)
    return best


def extend_plan(plan: np.ndarray, dt: float, seconds: float) -> np.ndarray:
    """``plan`` (K, 6) continued to ``seconds``: its last state moved along the road at its speed,
    lateral position held, heading straightened."""
    steps = math.ceil(seconds / dt - 1e-9)
    if len(plan) >= steps:
        return plan
    last = plan[-1]
    tail = np.repeat(last[None], steps - len(plan), axis=0)
    tail[:, IPHI] = 0.0
    tail[:, IX] = last[IX] + last[IU] * dt * np.arange(1, len(tail) + 1)
    return np.concatenate([plan, tail])


@dataclass
class Transition:
    t: float
    source: str
    target: str
    reason: str

    def record(self) -> dict:
        return {"t": round(self.t, 4), "from": self.source, "to": self.target, "reason": self.reason}


@dataclass
class Supervisor:
    """The degradation state machine; :meth:`step` decides, :meth:`target_speed` is the speed to plan for."""

    nominal_speed: float
    config: RiskConfig = RiskConfig()
    state: str = NOMINAL
    transitions: list[Transition] = field(default_factory=list)
    _calm: int = 0
    _fault_steps: list[int] = field(default_factory=list)
    _step: int = 0
    _target: float | None = None
    _t: float | None = None

    def _goal(self) -> float:
        if self.state in MANOEUVRING:
            return 0.0
        if self.state == DEGRADED:
            return self.nominal_speed * self.config.degraded_speed_factor
        return self.nominal_speed

    def target_speed(self) -> float:
        """The speed to plan for now: the state's, reached at ``speed_ramp_mps2`` (0 in the manoeuvre)."""
        if self.state in MANOEUVRING or self._target is None:
            return self._goal()
        return self._target

    def _ramp(self, t: float) -> None:
        goal = self._goal()
        if self._target is None or self._t is None:
            self._target = goal
        else:
            reach = self.config.speed_ramp_mps2 * max(t - self._t, 0.0)
            self._target = float(min(max(goal, self._target - reach), self._target + reach))
        self._t = t

    def planned_level(self, level: int) -> int:
        """The eq-5 level the planner sizes an object's field from in the current state."""
        return min(level + self.config.degraded_level_raise, 2) if self.state == DEGRADED else level

    def step(self, t: float, terms: RiskTerms, faults: Sequence[str] = (), urgent: Sequence[str] = (),
             speed: float | None = None, cannot_pass: str | None = None) -> Transition | None:
        """One decision, and the target speed moved on towards the state's."""
        transition = self._decide(t, terms, faults, urgent, speed, cannot_pass)
        self._ramp(t)
        return transition

    def _decide(self, t: float, terms: RiskTerms, faults: Sequence[str], urgent: Sequence[str],
                speed: float | None, cannot_pass: str | None) -> Transition | None:
        """One decision. ``faults`` make this a faulty step; ``urgent`` ones (among them) call for the
        minimal-risk manoeuvre at once: the vehicle no longer follows the loop's commands, and so
        does ``cannot_pass`` (why the planner cannot pass with d_req; None: it can). ``speed``
        (m/s, the vehicle's) ends the manoeuvre in the minimal-risk condition at standstill."""
        c = self.config
        self._step += 1
        if faults:
            self._fault_steps.append(self._step)
        self._fault_steps = [s for s in self._fault_steps if s > self._step - c.fault_window_steps]
        risk = terms.overall
        if self.state == MINIMAL_RISK_CONDITION:
            return None
        if self.state == MINIMAL_RISK:
            if speed is not None and speed <= c.standstill_mps:
                return self._go(t, MINIMAL_RISK_CONDITION, f"standstill reached ({speed:.2f} m/s), brake held")
            return None
        if urgent:
            return self._go(t, MINIMAL_RISK, f"vehicle not under command ({', '.join(urgent)})")
        if cannot_pass is not None:
            return self._go(t, MINIMAL_RISK, cannot_pass)
        if len(self._fault_steps) >= c.faults_for_minimal_risk:
            return self._go(t, MINIMAL_RISK, f"{len(self._fault_steps)} faulty steps in the last "
                                             f"{c.fault_window_steps} ({', '.join(faults) or 'recent faults'})")
        if risk >= c.too_high and terms.external >= c.elevated:
            return self._go(t, MINIMAL_RISK, f"overall risk {risk:.2f} ≥ {c.too_high} with external risk "
                                             f"{terms.external:.2f} ≥ {c.elevated} ({_dominant(terms)})")
        if risk >= c.elevated:
            self._calm = 0
            if self.state == NOMINAL:
                return self._go(t, DEGRADED, f"overall risk {risk:.2f} ≥ {c.elevated} ({_dominant(terms)})")
            return None
        if self.state == DEGRADED:
            self._calm = self._calm + 1 if risk < c.elevated - c.recover_margin else 0
            if self._calm >= c.calm_steps:
                return self._go(t, NOMINAL, f"overall risk below {c.elevated - c.recover_margin:.2f} for "
                                            f"{c.calm_steps} steps")
        return None

    def _go(self, t: float, target: str, reason: str) -> Transition:
        transition = Transition(t, self.state, target, reason)
        self.transitions.append(transition)
        self.state = target
        self._calm = 0
        return transition


def _dominant(terms: RiskTerms) -> str:
    named = {"perception E_pe": terms.perception, "prediction E_pr": terms.prediction,
             "planning E_pl": terms.planning, "predicted clearance": terms.clearance, "potential field": terms.field}
    name = max(named, key=named.get)
    return f"mostly {name} {named[name]:.2f}"

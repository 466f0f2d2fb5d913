"""Risk aggregation and the degradation policy of the self-surveillance loop (paper Section III).

Inherent risk R_i combines the algorithms' own uncertainty: perception E_pe (the tracks' filtered
risk score, E* by default, normalised by the score's maximum: C·ln 2 for E*), prediction E_pr and
planning E_pl (each in [0, 1]; the planner reports E_pl from solver failure, fallback and
constraint activity). External risk R_e is the collision
risk of the scene: time to collision with objects in the ego corridor, and the potential-field value
at the ego position. The overall risk is the noisy-or of the two, R = 1 − (1 − R_i)(1 − R_e):
either alone can make it high.

Policy (states and the reasons for every transition are logged):
    nominal   R < elevated           adapt: PUADM at the route's target speed
    degraded  elevated ≤ R < too_high  lower the target speed
    minimal_risk  R ≥ too_high, repeated faults, or the vehicle no longer under command (its
                  interface lost): stop in lane (latched for the rest of the run)
A state is left downwards only after ``calm_steps`` consecutive steps below its entry threshold,
so the vehicle does not oscillate between speeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

NOMINAL, DEGRADED, MINIMAL_RISK = "nominal", "degraded", "minimal_risk"


@dataclass(frozen=True)
class RiskConfig:
    elevated: float = 0.55
    too_high: float = 0.85
    calm_steps: int = 30
    degraded_speed_factor: float = 0.6
    ttc_warn_s: float = 2.0               # R_e from TTC starts above 0 below this time to collision
    ttc_critical_s: float = 0.7           # ... and reaches 1 at this one
    corridor_half_width_m: float = 1.4    # objects laterally closer than this are "in the path"
    field_weight: float = 0.5             # inside an object's zone is a warning sign, not a collision
    fault_window_steps: int = 30
    faults_for_minimal_risk: int = 10

    def __post_init__(self) -> None:
        if not 0.0 < self.elevated < self.too_high <= 1.0:
            raise ValueError("risk thresholds need 0 < elevated < too_high <= 1")
        if not 0.0 <= self.ttc_critical_s < self.ttc_warn_s:
            raise ValueError("TTC thresholds need 0 <= critical < warn")
        if self.calm_steps < 1 or self.fault_window_steps < 1 or self.faults_for_minimal_risk < 1:
            raise ValueError("step counts must be >= 1")
        # Degraded must mean slower, and a zero corridor or field weight would blind R_e.
        if not 0.0 <= self.degraded_speed_factor < 1.0:
            raise ValueError(f"degraded_speed_factor must lie in [0, 1), got {self.degraded_speed_factor}")
        if not (self.corridor_half_width_m > 0 and self.field_weight > 0):
            raise ValueError("corridor_half_width_m and field_weight must be > 0")


@dataclass
class RiskTerms:
    perception: float = 0.0   # E_pe, normalised
    prediction: float = 0.0   # E_pr
    planning: float = 0.0     # E_pl
    ttc: float = 0.0          # R_e from time to collision
    field: float = 0.0        # R_e from the potential field at the ego position

    @property
    def inherent(self) -> float:
        return _noisy_or([self.perception, self.prediction, self.planning])

    @property
    def external(self) -> float:
        return max(self.ttc, self.field)

    @property
    def overall(self) -> float:
        return _noisy_or([self.inherent, self.external])

    def record(self) -> dict:
        return {"inherent": round(self.inherent, 4), "external": round(self.external, 4),
                "overall": round(self.overall, 4),
                "terms": {k: round(getattr(self, k), 4)
                          for k in ("perception", "prediction", "planning", "ttc", "field")}}


def _noisy_or(values: Sequence[float]) -> float:
    return float(1.0 - np.prod([1.0 - min(max(v, 0.0), 1.0) for v in values]))


def perception_risk(scores: Sequence[float], maximum: float) -> float:
    """E_pe term: the most uncertain track's filtered risk score over the score's maximum
    (:meth:`sotif.quantify.scores.RiskScore.maximum`; C·ln 2 for E*), clipped to [0, 1]."""
    if not len(scores):
        return 0.0
    return float(min(max(scores) / maximum, 1.0))


def ttc_risk(ego_speed: float, objects_xy_speed: Sequence[tuple[float, float, float]],
             config: RiskConfig) -> tuple[float, float]:
    """(R_e from TTC, the smallest TTC in s) over objects in the ego corridor ahead.

    Each object is (longitudinal gap m, lateral offset m, its forward speed m/s) relative to ego.
    """
    best = float("inf")
    for gap, lateral, speed in objects_xy_speed:
        closing = ego_speed - speed
        if gap > 0 and abs(lateral) < config.corridor_half_width_m and closing > 1e-6:
            best = min(best, gap / closing)
    if not np.isfinite(best):
        return 0.0, best
    span = config.ttc_warn_s - config.ttc_critical_s
    return float(np.clip((config.ttc_warn_s - best) / span, 0.0, 1.0)), best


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
    """The degradation state machine; ``step`` returns the state and the target speed to plan for."""

    nominal_speed: float
    config: RiskConfig = RiskConfig()
    state: str = NOMINAL
    transitions: list[Transition] = field(default_factory=list)
    _calm: int = 0
    _fault_steps: list[int] = field(default_factory=list)
    _step: int = 0

    def target_speed(self) -> float:
        if self.state == MINIMAL_RISK:
            return 0.0
        if self.state == DEGRADED:
            return self.nominal_speed * self.config.degraded_speed_factor
        return self.nominal_speed

    def step(self, t: float, terms: RiskTerms, faults: Sequence[str] = (),
             urgent: Sequence[str] = ()) -> Transition | None:
        """One decision. ``faults`` make this a faulty step; ``urgent`` ones (among them) call for the
        minimal-risk manoeuvre at once: the vehicle no longer follows the loop's commands."""
        c = self.config
        self._step += 1
        if faults:
            self._fault_steps.append(self._step)
        self._fault_steps = [s for s in self._fault_steps if s > self._step - c.fault_window_steps]
        risk = terms.overall
        if self.state == MINIMAL_RISK:
            return None
        if urgent:
            return self._go(t, MINIMAL_RISK, f"vehicle not under command ({', '.join(urgent)})")
        if len(self._fault_steps) >= c.faults_for_minimal_risk:
            return self._go(t, MINIMAL_RISK, f"{len(self._fault_steps)} faulty steps in the last "
                                             f"{c.fault_window_steps} ({', '.join(faults) or 'recent faults'})")
        if risk >= c.too_high:
            return self._go(t, MINIMAL_RISK, f"overall risk {risk:.2f} ≥ {c.too_high} ({_dominant(terms)})")
        if risk >= c.elevated:
            self._calm = 0
            if self.state == NOMINAL:
                return self._go(t, DEGRADED, f"overall risk {risk:.2f} ≥ {c.elevated} ({_dominant(terms)})")
            return None
        if self.state == DEGRADED:
            self._calm += 1
            if self._calm >= c.calm_steps:
                return self._go(t, NOMINAL, f"overall risk below {c.elevated} for {c.calm_steps} steps")
        return None

    def _go(self, t: float, target: str, reason: str) -> Transition:
        transition = Transition(t, self.state, target, reason)
        self.transitions.append(transition)
        self.state = target
        self._calm = 0
        return transition


def _dominant(terms: RiskTerms) -> str:
    named = {"perception E_pe": terms.perception, "prediction E_pr": terms.prediction,
             "planning E_pl": terms.planning, "time to collision": terms.ttc, "potential field": terms.field}
    name = max(named, key=named.get)
    return f"mostly {name} {named[name]:.2f}"

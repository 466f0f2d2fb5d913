"""Fault injection for the online loop: the faults the loop is designed to survive, on demand.

A fault is ``KIND@START-STOP[:ARG]`` (steps, inclusive), e.g. ``member_raise@10-20:2`` (member 2
raises on steps 10..20), ``member_nan@30-31:0``, ``member_slow@5-6:1`` (misses its deadline),
``corrupt_frame@40-44``, ``mpc_failure@60-62``, ``stage_overrun@70-70:tracking``. The faults at
the vehicle interface (``can_drop``, ``can_delay``, ``can_freeze``, ``can_checksum``, ``plant_kill``)
parse to :class:`sotif.sil.InterfaceFault`: they act on the CAN frames, so they need the plant over
CAN (``--plant can``), and the plant's controller applies them, not this module.
Each is produced through the real failure path: an exception from the member's inference, a NaN
head output that validation rejects, a late future, an undecodable frame, a planner whose time
budget is exceeded, a stage that stalls past its budget. On simulated time (the default) the
lateness is simulated too, so a faulty run reproduces whatever the load: a slow member's future
fails with the timeout a late one gets, and a stalled stage is charged ``overrun_s`` of simulated
time; with ``realtime`` they really sleep and the wall clock judges them. Faults reach the ensemble and the planner
through wrappers made for one run (:meth:`FaultInjector.ensemble`, :meth:`FaultInjector.planner`):
the ensemble and planner themselves are never changed, so one ensemble serves several runs.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sotif.errors import InputError
from sotif.perception.detector import Detector
from sotif.perception.ensemble import Ensemble
from sotif.planning.planner import Planner, PlanResult
from sotif.quantify.types import MemberDetections
from sotif.sil.faults import KINDS as INTERFACE_KINDS, InterfaceFault, parse_spec, spec_kind

MEMBER_FAULTS = ("member_raise", "member_nan", "member_slow")
KINDS = MEMBER_FAULTS + ("corrupt_frame", "mpc_failure", "stage_overrun")   # the loop's own
STAGES = ("render", "perception", "tracking", "planning")


@dataclass(frozen=True)
class Fault:
    kind: str
    start: int
    stop: int
    member: int = 0
    stage: str = "tracking"

    def active(self, step: int) -> bool:
        return self.start <= step <= self.stop

    @classmethod
    def parse(cls, text: str) -> Fault | InterfaceFault:
        """A fault of the loop's stages, or one at the vehicle interface (an :class:`InterfaceFault`)."""
        if spec_kind(text) in INTERFACE_KINDS:
            return InterfaceFault.parse(text)
        kind, start, stop, arg = parse_spec(text, KINDS + INTERFACE_KINDS, "fault", "ARG")
        if kind in MEMBER_FAULTS:
            if arg is not None and not arg.isdigit():
                raise InputError(f"bad fault {text!r}: the argument of a member fault is the member index")
            return cls(kind, start, stop, member=int(arg or 0))
        if kind == "stage_overrun":
            if arg is not None and arg not in STAGES:
                raise InputError(f"bad fault {text!r}: stage must be one of {', '.join(STAGES)}")
            return cls(kind, start, stop, stage=arg or "tracking")
        if arg is not None:
            raise InputError(f"bad fault {text!r}: {kind} takes no argument")
        return cls(kind, start, stop)


class _FaultyMember(Detector):
    """Wraps one ensemble member; misbehaves on the steps its faults name."""

    def __init__(self, member: Detector, injector: FaultInjector, index: int):
        self._member = member
        self._injector = injector
        self._index = index
        self.spec, self.class_names, self.name = member.spec, member.class_names, member.name

    def candidates(self, tensor, transform, member: int = 0, name: str | None = None,
                   min_score: float = 0.0) -> MemberDetections:
        kinds = self._injector.member_faults(self._index)
        if "member_raise" in kinds:
            raise RuntimeError("injected fault: inference raised")
        if "member_slow" in kinds:
            if not self._injector.realtime:
                raise TimeoutError(f"simulated: answers {self._injector.slow_s * 1e3:.0f} ms late, past its deadline")
            time.sleep(self._injector.slow_s)
        dets = self._member.candidates(tensor, transform, member, name, min_score)
        if "member_nan" in kinds:
            probs = dets.probs.copy()
            probs[:, 0] = np.nan
            return MemberDetections(dets.boxes, probs, member, name or dets.name)  # rejected like a real NaN head
        return dets


class _FaultyPlanner:
    """Wraps the run's planner; on an ``mpc_failure`` step it plans with a time budget no solve
    meets, so the planner takes its own failure path."""

    def __init__(self, planner: Planner, injector: FaultInjector):
        self._planner = planner
        self._injector = injector

    def __getattr__(self, name: str):
        return getattr(self._planner, name)

    def step(self, ego_state, objects, target_speed: float | None = None) -> PlanResult:
        budget = 1e-9 if self._injector.planner_fails() else None
        return self._planner.step(ego_state, objects, target_speed, time_budget_s=budget)


class FaultInjector:
    """The faults of one run; the loop tells it the step (:meth:`set_step`) before each step's stages."""

    def __init__(self, faults: Sequence[Fault] = (), slow_s: float = 0.25, overrun_s: float = 0.12,
                 realtime: bool = False):
        self.faults = list(faults)
        self.realtime = realtime
        self.slow_s = slow_s
        self.overrun_s = overrun_s
        self._step = -1

    def ensemble(self, ensemble: Ensemble) -> Ensemble:
        """``ensemble`` with the members that faults name wrapped (itself when no fault names one)."""
        named = {f.member for f in self.faults if f.kind in MEMBER_FAULTS}
        if not named:
            return ensemble
        outside = sorted(t for t in named if t >= len(ensemble))
        if outside:
            raise InputError(f"fault names member {outside[0]} but the ensemble has {len(ensemble)}")
        return ensemble.with_members([_FaultyMember(m, self, t) if t in named else m
                                      for t, m in enumerate(ensemble.members)])

    def planner(self, planner: Planner) -> Planner:
        """``planner`` failing on the ``mpc_failure`` steps (itself when there are none)."""
        return _FaultyPlanner(planner, self) if any(f.kind == "mpc_failure" for f in self.faults) else planner

    def set_step(self, step: int) -> None:
        self._step = step

    def member_faults(self, member: int) -> set[str]:
        return {f.kind for f in self.faults if f.kind in MEMBER_FAULTS and f.member == member and f.active(self._step)}

    def planner_fails(self) -> bool:
        return self._active("mpc_failure", self._step)

    def _active(self, kind: str, step: int, stage: str | None = None) -> bool:
        return any(f.kind == kind and f.active(step) and (stage is None or f.stage == stage) for f in self.faults)

    def corrupt_frame(self, step: int, image: np.ndarray | None) -> np.ndarray | None:
        if image is not None and self._active("corrupt_frame", step):
            ok, jpeg = cv2.imencode(".jpg", image)
            broken = np.frombuffer(jpeg.tobytes()[:64], dtype=np.uint8)   # a truncated transfer
            return cv2.imdecode(broken, cv2.IMREAD_COLOR)
        return image

    def stall(self, stage: str, step: int) -> float:
        """The stage's injected stall on this step, s (0 without one); slept through only in realtime."""
        if not self._active("stage_overrun", step, stage):
            return 0.0
        if self.realtime:
            time.sleep(self.overrun_s)
        return self.overrun_s

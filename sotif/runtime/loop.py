"""The online self-surveillance loop (the paper's Fig. 2, closed): one step per camera frame.

    frame → ensemble (fault-tolerant) → ensemble objects with SOTIF entropy → tracks (filtered
    entropy/class) → monocular ranging → risk aggregation → supervisor state → PUADM / baseline
    → vehicle plant

With the synthetic world as the frame source, the frame is rendered from the ego vehicle's actual
pose every step, so perception, quantification and mitigation form one loop. Every step goes to
the run log; no fault ends the loop:

    member raises / NaN / misses its deadline → that member counts as not detecting (eq 4 raises E*)
    corrupt or lost frame        → tracks coast on their prediction with growing entropy
    MPC failure                  → the planner's fallback (brake in lane), E_pl = 1
    stage over its time budget   → recorded as a fault
    vehicle interface fault      → a fault of the step whose period it hit (a plant over CAN:
                                   lost, late, frozen or corrupted frames); the supervisor's next
                                   decision is the first to count it
    plant gone or in its safe stop → the minimal-risk manoeuvre at once (the vehicle no longer
                                   follows the loop's commands)
    repeated faults              → the supervisor's minimal-risk manoeuvre

Time is simulated by default (``LoopConfig.realtime`` False): a step takes Δt whatever the machine
needs for it, so member deadlines, stage budgets and the planner's time budget do not act; only an
injected fault makes a member late or a stage overrun (on simulated time too, see
:mod:`sotif.runtime.faults`). Same inputs, config and seed then give the same run to the bit,
whatever the load. With ``realtime`` every budget is judged on the wall clock, as on a vehicle.
Either way the wall-clock measurements are logged, only in timing fields (:data:`TIMING_FIELDS`).

In the minimal-risk states the commands come from :class:`~sotif.runtime.manoeuvre.MinimalRiskManoeuvre`,
not the planner; in the degraded state the planner gets every object one level more uncertain
(:meth:`~sotif.runtime.risk.Supervisor.planned_level`) and a lower target speed.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Protocol

import cv2
import numpy as np
from tqdm import tqdm

from sotif.errors import InputError
from sotif.perception.ensemble import Ensemble
from sotif.planning.field import FieldConfig, field_size, object_field_exponent
from sotif.planning.objects import PlanningObject
from sotif.planning.occupancy import OCCUPIED_DISTANCE_M
from sotif.planning.planner import STATUS_FALLBACK, Planner, PlanResult
from sotif.planning.vehicle import IPHI, IU, IX, IY, VehiclePlant
from sotif.quantify.scores import risk_score
from sotif.quantify.types import PESOTIF_CLASSES, EnsembleObjects
from sotif.runtime.faults import FaultInjector
from sotif.runtime.log import RunLog
from sotif.runtime.manoeuvre import ManoeuvreConfig, MinimalRiskManoeuvre
from sotif.runtime.ranging import RangedTrack, Ranger, RangingConfig
from sotif.runtime.risk import (
    MANOEUVRING,
    MINIMAL_RISK,
    MINIMAL_RISK_CONDITION,
    PlanClearance,
    PredictedObject,
    RiskConfig,
    RiskTerms,
    Supervisor,
    Transition,
    perception_risk,
    plan_clearance_risk,
)
from sotif.runtime.tracking import Tracker, TrackerConfig
from sotif.scenario.geometry import ego_pose, to_ego
from sotif.scenario.record import (
    FRAME_LOST,
    INTERFACE,
    MEMBER_FAULT,
    OVER_BUDGET,
    PERCEPTION_FAILED,
    PLANNER_FALLBACK,
    ActorState,
    CanFrame,
    CompressedImage,
    Event,
    Perception,
    Plan,
    Risk,
    StateChange,
    Step,
    SupervisorState,
    Timings,
    Tracks,
    TrackState,
    Truth,
    VehicleState,
    from_json,
)
from sotif.sil import LOSS_OF_CONTROL, CanPlant


class FrameProvider(Protocol):
    """Gives the camera frame of a step (BGR uint8), or ``None`` when no usable frame came."""

    def __call__(self, step: int, t: float, ego_state: np.ndarray) -> np.ndarray | None: ...


# Where the wall clock is logged (everything else in a run's log and summary reproduces to the bit):
# every key ending in "_ms" or holding "_ms_" (the /timings message's stages_ms, the plan's
# solve_ms / solve_cpu_ms / step_ms, the summary's solve_ms_median, stage_ms_median, ...) and the
# CAN frames' "timestamp".
TIMING_FIELDS = ("*_ms", "*_ms_*", "timestamp")


def is_timing_field(name: str) -> bool:
    return name.endswith("_ms") or "_ms_" in name or name == "timestamp"


def without_timing(value):
    """``value`` (a logged message or a summary, as JSON data) with its timing fields left out."""
    if isinstance(value, dict):
        return {k: without_timing(v) for k, v in value.items() if not is_timing_field(k)}
    if isinstance(value, list):
        return [without_timing(v) for v in value]
    return value


@dataclass(frozen=True)
class Budgets:
    """Per-stage time budgets (ms), judged on the wall clock only with ``LoopConfig.realtime`` (else
    only an injected stall or slow member can break one). A simulation step is not real time, so
    these are generous by default; on a vehicle they follow from the frame period (33 ms at 30 Hz)."""

    render_ms: float = 60.0
    perception_ms: float = 80.0
    tracking_ms: float = 10.0
    planning_ms: float = 33.0
    member_deadline_ms: float = 60.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if not getattr(self, f.name) > 0:   # NaN included
                raise InputError(f"budget {f.name} must be > 0 ms, got {getattr(self, f.name)}")


@dataclass(frozen=True)
class LoopConfig:
    """Everything the online loop's own stages are tuned by (Table II and the loop's defaults)."""

    tracker: TrackerConfig = TrackerConfig()
    ranging: RangingConfig = RangingConfig(camera_ahead_of_cg_m=1.0)
    risk: RiskConfig = RiskConfig()
    budgets: Budgets = Budgets()
    field: FieldConfig = FieldConfig()
    relevant_ahead_m: float = 60.0     # tracks farther ahead do not matter within the horizon
    relevant_margin_m: float = 2.0     # ... nor tracks farther than this off the road's edges
    jpeg_quality: int = 80             # of the logged camera frames
    manoeuvre: ManoeuvreConfig = ManoeuvreConfig()
    realtime: bool = False             # budgets on the wall clock (else simulated time: reproducible)

    def __post_init__(self) -> None:
        if not (self.relevant_ahead_m > 0 and self.relevant_margin_m >= 0):
            raise InputError("relevant_ahead_m must be > 0 m and relevant_margin_m >= 0 m")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")


@dataclass
class StepRecord:
    """One step as the stages left it (live objects); :func:`step_message` turns it into the
    step's logged :class:`~sotif.scenario.record.Step`."""

    step: int
    t: float
    state: np.ndarray
    objects: EnsembleObjects | None
    ranged: list[RangedTrack]
    risk: RiskTerms
    state_name: str
    target_speed: float
    plan: PlanResult
    timings_ms: dict[str, float]
    faults: list[Event]
    transition: Transition | None
    clearance: PlanClearance = field(default_factory=PlanClearance)
    planning_objects: list[PlanningObject] = field(default_factory=list)
    truth: list[ActorState] | None = None
    image: np.ndarray | None = None   # kept only until the step is logged
    can_frames: list[CanFrame] = field(default_factory=list)


@dataclass
class RunSummary:
    steps: list[StepRecord] = field(default_factory=list)


def _external_field(ego_x: float, ego_y: float, objects: Sequence[PlanningObject], config: FieldConfig) -> float:
    """Peak-relative value of the nearest object field at the ego position, with the class-only
    field size: how deep the vehicle is inside an object's zone, irrespective of uncertainty."""
    best = 0.0
    for obj in objects:
        length, width = field_size(obj.class_name, 0, False, config)
        beta = object_field_exponent(ego_x - obj.x, ego_y - obj.y, obj.heading, length, width, config.shape)
        best = max(best, float(math.exp(float(beta))))
    return best


def cannot_pass_reason(plan: PlanResult | None) -> str | None:
    """Why the last plan gave up passing with d_req (the supervisor's reason), None if it did not."""
    if plan is None or not plan.cannot_pass:
        return None
    d_req = "" if plan.required_clearance_m is None else f" {plan.required_clearance_m:.2f} m"
    return (f"the adjacent lane is occupied and the planner cannot pass with d_req{d_req} inside its lane "
            f"({'it stops' if plan.stopping else 'too late to stop'} before the object)")


class OnlineLoop:
    """Wires the stages; :meth:`run` drives ``steps`` steps and logs every one."""

    def __init__(self, *, ensemble: Ensemble, planner: Planner, plant: VehiclePlant | CanPlant, frames: FrameProvider,
                 camera, nominal_speed: float, dt: float, config: LoopConfig = LoopConfig(),
                 faults: FaultInjector | None = None, log: RunLog | None = None, topic_prefix: str = "",
                 truth: Callable[[float], list[ActorState]] | None = None):
        """Everything is in the planning frame: ``frames`` renders from a planning-frame ego state,
        ranging places tracks in it, and ``truth`` gives the actors' true states in it."""
        self.ensemble = ensemble
        self.planner = planner
        self.plant = plant
        self.frames = frames
        self.dt = dt
        self.config = config
        # The track's level is what PUADM sizes its fields from, so it must use the ensemble's
        # (possibly calibrated) thresholds on its selected score's scale, never Table II's by default.
        self.tracker = Tracker(replace(config.tracker, thresholds=ensemble.config.thresholds))
        # Traffic beyond the lane's left line is held out of view for the planner's occupancy. An
        # object right of it matters only until the rear passes it, where a held prediction's
        # growing 3σ extent read as a clearance shortfall (docs/fidelity.md).
        self.ranger = Ranger(camera, config.ranging, traffic_left_of=planner.road.lane_line(planner.lane + 1))
        self.supervisor = Supervisor(nominal_speed, config.risk)
        self.manoeuvre = MinimalRiskManoeuvre(planner.road, planner.problem, config.manoeuvre,
                                              config.risk.velocity_sigmas)
        self.budgets = config.budgets
        self.faults = faults or FaultInjector()
        self.log = log
        self.prefix = topic_prefix.rstrip("/")
        self.truth = truth
        # E_pe is the tracks' filtered score over that score's maximum (C·ln 2 for E*).
        self.score_maximum = risk_score(ensemble.config.score).maximum(len(ensemble.class_names))
        self._rear = plant.params.length / 2
        self._interface_faults: list[Event] = []   # of the last plant step, for the next decision
        self._unlogged: StepRecord | None = None   # the last whole step, until the log has it

    # -------------------------------------------------------------------------------- stages
    def _perceive(self, step: int, image: np.ndarray | None, faults: list[Event]) -> EnsembleObjects | None:
        if image is None:
            faults.append(Event.of_fault(FRAME_LOST, "render",
                                         "frame lost or corrupt: tracks coast with growing uncertainty"))
            return None
        try:
            deadline_s = self.budgets.member_deadline_ms / 1e3 if self.config.realtime else None
            dets, member_faults = self.ensemble.tolerant_member_candidates(image, deadline_s=deadline_s)
            faults += [Event.of_fault(MEMBER_FAULT, "perception", f"member {f.member} {f.kind}: {f.message}",
                                      member=f.member, detail=f.kind) for f in member_faults]
            return self.ensemble.merge(self.ensemble.suppress(dets))
        except Exception as exc:  # noqa: BLE001 - perception must never end the loop
            faults.append(Event.of_fault(PERCEPTION_FAILED, "perception",
                                         f"perception failed ({type(exc).__name__}: {exc}); frame treated as lost"))
            return None

    def _planning_objects(self, ranged: Sequence[RangedTrack], state: np.ndarray) -> list[PlanningObject]:
        """Tracks on or next to the road ahead become the planner's objects."""
        out = []
        road = self.planner.road
        for r in ranged:
            rel = float(to_ego(r.x, r.y, *ego_pose(state))[0])
            # Traffic beyond the lane's left line stays while it may occupy the adjacent lane (a track
            # coasted out of the camera's view); anything else matters no further than the rear.
            behind = OCCUPIED_DISTANCE_M if r.y >= self.ranger.traffic_left_of else self._rear + 1.0
            if rel < -behind or rel > self.config.relevant_ahead_m:
                continue  # behind the vehicle, or too far to matter within the horizon
            margin = self.config.relevant_margin_m
            if not road.right_edge - margin <= r.y <= road.left_edge + margin:
                continue  # off the road and its shoulders
            # A class the planner has no field for (a user's own taxonomy) is planned as a person,
            # the largest field: the conservative reading of "unknown".
            name = r.track.class_name if r.track.class_name in PESOTIF_CLASSES else "person"
            heading, course, speed = self.tracker.planning_motion(r.track.id, r.vx, r.vy)
            out.append(PlanningObject(name, r.x, r.y, heading, speed, r.track.level, track_id=r.track.id,
                                      sigma_y=r.track.lateral_sigma_m(r.range_m, self.ranger.camera.focal),
                                      course=course))
        return out

    def _risk(self, state: np.ndarray, ranged: Sequence[RangedTrack], predicted: Sequence[PredictedObject],
              plan: PlanResult | None) -> tuple[RiskTerms, PlanClearance]:
        objects = [p.object for p in predicted]
        params = self.plant.params
        clearance = plan_clearance_risk(self._plan_ahead(state, plan), self.dt, predicted, params.length / 2,
                                        params.width / 2, self.supervisor.config)
        # A fallback is a planning failure; bounds the plan leans on are a milder sign of strain.
        planning = 0.0
        if plan is not None:
            planning = 1.0 if plan.status == STATUS_FALLBACK else 0.5 * min(1.0, plan.constraint_activity)
        field_term = self.supervisor.config.field_weight * _external_field(state[IX], state[IY], objects,
                                                                            self.config.field)
        relevant = {o.track_id for o in objects}
        scores = [r.track.entropy for r in ranged if r.track.id in relevant]
        terms = RiskTerms(perception=perception_risk(scores, self.score_maximum), planning=planning,
                          clearance=clearance.risk, field=field_term)
        return terms, clearance

    def _plan_ahead(self, state: np.ndarray, plan: PlanResult | None) -> np.ndarray:
        """The ego's predicted states from now: the last plan (made a step ago, so from its second
        state on), or before the first plan the present motion held."""
        if plan is not None and np.isfinite(plan.predicted_states).all():
            return plan.predicted_states[1:]
        steps = self.planner.problem.config.horizon
        ahead = np.repeat(state[None], steps, axis=0)
        t = np.arange(steps) * self.dt
        ahead[:, IX] += float(state[IU]) * math.cos(state[IPHI]) * t
        ahead[:, IY] += float(state[IU]) * math.sin(state[IPHI]) * t
        return ahead

    # ---------------------------------------------------------------------------------- step
    def step(self, step: int, state: np.ndarray, previous_plan: PlanResult | None) -> StepRecord:
        t = step * self.dt
        faults: list[Event] = []
        timings: dict[str, float] = {}
        stalls: dict[str, float] = {}   # injected, s: a stage's time on the simulated clock
        self.faults.set_step(step)

        # The log's writer process writes the step before beside this one's one-thread stages; it
        # keeps off the cores while the members run.
        self._hand_to_log()
        t0 = time.perf_counter()
        stalls["render"] = self.faults.stall("render", step)
        image = self.faults.corrupt_frame(step, self.frames(step, t, state))
        timings["render"] = (time.perf_counter() - t0) * 1e3

        t0 = time.perf_counter()
        stalls["perception"] = self.faults.stall("perception", step)
        with self.log.keep_off() if self.log is not None else contextlib.nullcontext():
            objects = self._perceive(step, image, faults)
        timings["perception"] = (time.perf_counter() - t0) * 1e3

        t0 = time.perf_counter()
        stalls["tracking"] = self.faults.stall("tracking", step)
        # Snapshots: the tracker mutates its tracks, the step record must keep this step's values.
        pose = float(state[IX]), float(state[IY]), float(state[IPHI])
        tracks = [copy.copy(tr) for tr in self.tracker.update(objects, t, self.ranger.out_of_view(t, *pose))
                  if tr.confirmed]
        # What the manoeuvre's memory forgets: a young track the tracker has just dropped outside
        # the camera's view (asked before ranging forgets it), as likely a duplicate or a ghost as
        # an object. An established one (the worker leaving the view beside the vehicle) and one
        # missed in view (the tracker also drops a worker the ensemble fails on, squatting) stay
        # remembered (docs/fidelity.md, "The manoeuvre's memory and the tracker's drops").
        forget = self.tracker.vanished - self.ranger.in_view(self.tracker.vanished, t, *pose)
        ranged = self.ranger.update([tr for tr in tracks if tr.misses == 0], t, *pose,
                                    coasting=[tr for tr in tracks if tr.misses > 0])
        planning_objects = self._planning_objects(ranged, state)
        covariance = {r.track.id: r.covariance for r in ranged}
        predicted = [PredictedObject(o, covariance.get(o.track_id)) for o in planning_objects]
        timings["tracking"] = (time.perf_counter() - t0) * 1e3

        terms, clearance = self._risk(state, ranged, predicted, previous_plan)
        interface, self._interface_faults = self._interface_faults, []
        urgent = [f.message for f in interface if f.detail in LOSS_OF_CONTROL]
        transition = self.supervisor.step(t, terms, [f.message for f in faults + interface], urgent,
                                          speed=float(state[IU]), cannot_pass=cannot_pass_reason(previous_plan))
        target_speed = self.supervisor.target_speed()

        t0 = time.perf_counter()
        stalls["planning"] = self.faults.stall("planning", step)
        if self.supervisor.state in MANOEUVRING:
            if transition is not None and transition.target == MINIMAL_RISK:
                self.manoeuvre.start(previous_plan.command if previous_plan is not None else (0.0, 0.0))
            plan = self.manoeuvre.step(state, predicted, forget)
        else:
            planned = [replace(o, level=self.supervisor.planned_level(o.level)) for o in planning_objects]
            plan = self.planner.step(state, planned, target_speed)
        timings["planning"] = (time.perf_counter() - t0) * 1e3
        if plan.status == STATUS_FALLBACK:
            faults.append(Event.of_fault(PLANNER_FALLBACK, "planning", f"planner fallback: {plan.fallback_reason}"))

        for stage, limit in (("render", self.budgets.render_ms), ("perception", self.budgets.perception_ms),
                             ("tracking", self.budgets.tracking_ms), ("planning", self.budgets.planning_ms)):
            spent = timings[stage] if self.config.realtime else stalls[stage] * 1e3
            if spent > limit:
                faults.append(Event.of_fault(OVER_BUDGET, stage,
                                             f"stage {stage} over budget ({spent:.1f} ms > {limit:.0f} ms)"))
        return StepRecord(step, t, state.copy(), objects, ranged, terms, self.supervisor.state, target_speed,
                          plan, timings, faults, transition, clearance, planning_objects,
                          self.truth(t) if self.truth else None, image)

    def run(self, steps: int, x0, progress: bool = True, desc: str = "loop",
            ends: Callable[[float, np.ndarray, bool], bool] | None = None) -> RunSummary:
        """At most ``steps`` steps from ``x0``; fewer where ``ends(t, state, held)`` (the scenario's
        :meth:`~sotif.scenario.base.Scenario.run_end`), asked after each step with the time and
        state reached, says the outcome is settled; ``held``: the supervisor is in the minimal-risk
        condition, the one standstill that is for good (the manoeuvre holds it; a planner that
        stops may set off again)."""
        if steps < 1:
            raise InputError(f"steps must be >= 1, got {steps}")
        state = np.asarray(x0, dtype=float).copy()
        summary = RunSummary()
        plan = None
        for k in tqdm(range(steps), desc=desc, unit="step", disable=not progress):
            record = self.step(k, state, plan)
            plan = record.plan
            summary.steps.append(record)
            t0 = time.perf_counter()
            state = self.plant.step(state, plan.command)
            record.timings_ms["plant"] = (time.perf_counter() - t0) * 1e3
            if isinstance(self.plant, CanPlant):
                self._take_interface(record)
            if self.log is None:
                record.image = None
            else:
                self._unlogged = record
            if ends is not None and ends((k + 1) * self.dt, state, self.supervisor.state == MINIMAL_RISK_CONDITION):
                break
        if self.log is not None:
            self._hand_to_log()
            self.log.wait()   # every step on disk before the caller reads or changes the records
        return summary

    def _hand_to_log(self) -> None:
        """The last whole step to the log, whose writer process builds its message and writes it
        (the record is final: no stage changes it any more; the record travels pickled, its frame
        raw through shared memory: encoding the JPEG is the writer's work too)."""
        record, self._unlogged = self._unlogged, None
        if record is not None:
            image, record.image = record.image, None
            self.log.write_step_later(self.prefix, functools.partial(
                step_message, record, class_names=tuple(self.ensemble.class_names), members=len(self.ensemble),
                jpeg_quality=self.config.jpeg_quality), record.can_frames, image)

    def _take_interface(self, record: StepRecord) -> None:
        """What the step's period brought at the vehicle interface: its faults join the step's, its
        frames the step's log."""
        self._interface_faults = [Event.of_fault(INTERFACE, "plant", str(e), detail=e.kind)
                                  for e in self.plant.take_events()]
        record.faults += self._interface_faults
        record.can_frames = [from_json(CanFrame, f) for f in self.plant.take_frames()]


def step_message(r: StepRecord, image: np.ndarray | None, class_names: Sequence[str], members: int,
                 jpeg_quality: int) -> Step:
    """The step as the run log keeps it: ``r`` with its camera frame ``image`` (JPEG-encoded at
    ``jpeg_quality``), perceived by ``members`` members that know ``class_names``."""
    jpeg = None
    if image is not None:
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        jpeg = CompressedImage.from_jpeg(data.tobytes(), r.t) if ok else None
    transition = None if r.transition is None else from_json(StateChange, r.transition.record())
    events = list(r.faults) + ([] if transition is None else [Event.of_transition(transition)])
    return Step(
        t=r.t, image=jpeg,
        perception=Perception(r.objects.records() if r.objects is not None else [],
                              list(class_names), members, r.objects is None),
        tracks=Tracks([from_json(TrackState, {**x.track.record(), **x.record()}) for x in r.ranged]),
        risk=from_json(Risk, {**r.risk.record(), **r.clearance.record()}),
        state=SupervisorState(r.state_name, float(r.target_speed), transition),
        plan=Plan.of(r.plan), vehicle=VehicleState.of(r.t, r.state),
        timings=Timings({k: round(v, 3) for k, v in r.timings_ms.items()},
                        [e.stage for e in r.faults if e.fault == OVER_BUDGET]),
        truth=None if r.truth is None else Truth(r.truth),
        events=events)

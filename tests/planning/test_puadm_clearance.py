"""PUADM's d_req in the MPC (issue #11 item 2): pass with the clearance, keep to the lane when the
adjacent lane is occupied, or stop before the object; the baseline keeps the paper's behaviour.

The scenarios are built here from PlanningObjects (a worker 30 m ahead, walking along the road at
1 m/s, and optionally stepping towards the lane centre), so that the planner is tested on what it
is given rather than on a scenario's script."""

import math

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning.clearance import required_clearance
from sotif.planning.mpc import MPCConfig, MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.occupancy import OCCUPIED_DISTANCE_M, occupies
from sotif.planning.planner import make_planner
from sotif.planning.vehicle import IPHI, IU, IX, IY, VehicleModel, VehicleParams, VehiclePlant

DT = 0.033
STEPS = 152                 # 5 s
BODY = VehicleParams()
HALF_L, HALF_W = BODY.length / 2, BODY.width / 2
WORKER_RADIUS = 0.3
LANE_LINE = 1.75            # the ego lane's left line (Road(): 3.5 m lanes)


@pytest.fixture(scope="module")
def problem():
    return MPCProblem(VehicleModel(dt=DT))


def worker(t, y0=1.0, lateral_speed=0.0, stop_y=0.0, speed=1.0, level=2):
    """A worker ``y0`` m right of the lane centre, walking along the road at ``speed`` and
    stepping towards the lane centre at ``lateral_speed`` until ``stop_y`` m right of it. Its
    field stays along the lane (heading 0); it is predicted along its course."""
    step_time = (y0 - stop_y) / lateral_speed if lateral_speed > 0 else 0.0
    stepping = t < step_time
    y = -y0 + lateral_speed * min(t, step_time)
    vy = lateral_speed if stepping else 0.0
    return PlanningObject("person", 30.0 + speed * t, y, 0.0, math.hypot(speed, vy), level, track_id=1,
                          course=math.atan2(vy, speed))


def oncoming_car(t, x=120.0):
    return PlanningObject("car", x - 15.0 * t, 3.5, math.pi, 15.0, 0, track_id=2)


def drive(kind, source, problem, solver="realtime", speed=15.0):
    """Closed loop: the planner against the plant; each step's (t, state, result)."""
    planner = make_planner(kind, solver, problem=problem, time_budget_s=None, target_speed=speed)
    plant = VehiclePlant(dt=DT)
    x = np.array([speed, 0, 0, 0, 0, 0])
    trace = []
    for k in range(STEPS):
        t = k * DT
        # The worker until behind, traffic while it may occupy the lane (as ScriptedPerception).
        objects = [o for o in source(t) if o.x + WORKER_RADIUS >= x[IX] - HALF_L
                   or (o.class_name == "car" and o.x >= x[IX] - OCCUPIED_DISTANCE_M)]
        result = planner.step(x, objects)
        trace.append((t, x.copy(), result))
        x = plant.step(x, result.command)
    return trace


def outcome(trace, source):
    """Body-to-body lateral clearance to the worker while overlapping along the road (as the
    summaries measure it), the gap ahead at standstill, and the body's leftmost Y."""
    gaps, stopped_gap, leftmost = [], None, -math.inf
    for t, x, _ in trace:
        w = source(t)[0]
        c, s = math.cos(x[IPHI]), math.sin(x[IPHI])
        dx, dy = w.x - x[IX], w.y - x[IY]
        along, across = dx * c + dy * s, -dx * s + dy * c
        if abs(along) <= HALF_L + WORKER_RADIUS:
            gaps.append(abs(across) - HALF_W - WORKER_RADIUS)
        if x[IU] < 0.1 and along > 0:
            stopped_gap = along - HALF_L - WORKER_RADIUS
        leftmost = max(leftmost, x[IY] + HALF_W * c + HALF_L * abs(s))
    return (min(gaps) if gaps else None), stopped_gap, leftmost


@pytest.mark.parametrize("level", [0, 2])
def test_worker_stepping_in_puadm_passes_with_d_req_the_baseline_hits(problem, level):
    """From 1 m right of the lane centre to the centre at 0.5 m/s, ego 15 m/s, adjacent lane free."""
    def source(t):
        return [worker(t, lateral_speed=0.5, level=level)]
    d_req = required_clearance("person", level)
    gap, stopped, _ = outcome(drive("puadm", source, problem), source)
    assert (gap is not None and gap >= d_req - 0.01) or (gap is None and stopped is not None and stopped >= 0)
    assert gap is None or gap >= d_req - 0.01            # never passes closer than d_req
    base_gap, _, _ = outcome(drive("baseline", source, problem), source)
    assert base_gap < 0                                  # the paper's MPC-YOLO hits the worker


@pytest.mark.parametrize("level", [0, 2])
def test_worker_close_to_the_path_puadm_passes_with_d_req(problem, level):
    """y0 0.4, no lateral motion, free adjacent lane (issue #11: case 4 used to collide here)."""
    def source(t):
        return [worker(t, y0=0.4, level=level)]
    d_req = required_clearance("person", level)
    trace = drive("puadm", source, problem)
    gap, _, _ = outcome(trace, source)
    assert gap >= d_req - 0.01
    assert all(r.ok and r.clearance_ok and not r.stopping for *_, r in trace)
    assert trace[0][2].required_clearance_m == pytest.approx(d_req)
    # The baseline holds no d_req (the paper's MPC-YOLO), but its plans report that they break it.
    base = drive("baseline", source, problem)
    base_gap, _, _ = outcome(base, source)
    assert base_gap < d_req and not all(r.clearance_ok for *_, r in base)
    assert all(r.cost_terms["clearance"] < 1e-20 for *_, r in base)


@pytest.mark.parametrize("walking", [0.0, 1.0])
def test_oncoming_car_puadm_keeps_its_lane_and_stops_before_the_worker(problem, walking):
    """An uncertain worker at Table II's 1 m needs 1.5 m: with a car coming in the adjacent lane
    there is no room in the ego lane, so PUADM stops behind the worker and holds there (a walking
    one is not followed: the stop point does not move on)."""
    def source(t):
        return [worker(t, speed=walking, level=2), oncoming_car(t)]
    trace = drive("puadm", source, problem)
    gap, stopped, leftmost = outcome(trace, source)
    assert leftmost <= LANE_LINE + 0.01                  # never enters the occupied lane
    assert gap is None                                   # never draws alongside the worker
    assert all(r.stopping for *_, r in trace[1:] if r.ok)
    final = trace[-1][1]
    ahead = source(trace[-1][0])[0].x - final[IX] - HALF_L - WORKER_RADIUS
    assert ahead >= 0.0
    assert stopped is not None and stopped >= 0.0 and final[IU] < 0.1


@pytest.mark.parametrize("lateral_speed", [0.0, 0.5])
def test_at_20_mps_only_the_emergency_brake_stops_before_the_worker(problem, lateral_speed):
    """Ego 20 m/s, the worker 30 m ahead (26.35 m from the ego front to the stop point), no room
    beside it (an oncoming car): the service brake (4.84 m/s², built up over 0.5 s) needs
    20²/(2·4.84) + 20·0.5/2 = 46 m, the emergency brake (8 m/s², 0.25 s) 27.5 m against the 26.35 m
    plus the 2.5 m the worker walks meanwhile. PUADM takes it, keeps its lane and stops before the
    worker, standing or stepping in; with the emergency brake switched off it cannot."""
    def source(t):
        return [worker(t, lateral_speed=lateral_speed, level=2), oncoming_car(t, x=60.0)]

    def over_the_line_while_occupied(trace):
        return any(x[IY] + HALF_W * math.cos(x[IPHI]) + HALF_L * abs(math.sin(x[IPHI])) > LANE_LINE + 0.01
                   and occupies(oncoming_car(t, x=60.0).x - x[IX], -15.0, x[IU] * math.cos(x[IPHI]))
                   for t, x, _ in trace)

    trace = drive("puadm", source, problem, speed=20.0)
    gap, stopped, _ = outcome(trace, source)
    assert not over_the_line_while_occupied(trace)
    assert stopped is not None and stopped >= 0.0
    assert gap is None or gap >= 1.5 - 0.005          # once the car has gone by it may pass, with d_req
    assert trace[0][2].stopping and trace[0][2].emergency
    assert min(r.F_xT for *_, r in trace) < problem.config.force_min     # harder than the service brake
    service_only = MPCProblem(VehicleModel(dt=DT), MPCConfig(emergency_force_min=MPCConfig().force_min,
                                                             emergency_force_rate=MPCConfig().force_rate))
    trace = drive("puadm", source, service_only, speed=20.0)
    gap, stopped, _ = outcome(trace, source)
    assert not over_the_line_while_occupied(trace)    # it still keeps out of the occupied lane ...
    assert stopped is None and gap is not None and gap < 1.5   # ... but reaches the worker


def test_a_held_stop_survives_a_class_switch(problem):
    """Case 2's reading (a cone, then a person, both uncertain) of a worker stepping to the lane
    centre, the oncoming car in the way: PUADM stops and stays stopped 4 m behind, with no room to
    swerve round from there, after the switch; keyed by class, the switch released it and it
    crept on towards the worker."""
    def source(t):
        w = worker(t, y0=0.3, lateral_speed=0.5, level=2)
        cls = "traffic_cone" if t < 4.0 else "person"
        return [PlanningObject(cls, w.x, w.y, w.heading, w.speed, 2, track_id=1, course=w.course),
                oncoming_car(t, x=60.0)]
    trace = drive("puadm", source, problem, speed=8.0)
    gap, stopped, _ = outcome(trace, source)
    assert gap is None and stopped is not None and stopped > 0.0
    assert all(r.stopping for t, _, r in trace if t >= 4.0)
    assert trace[-1][1][IU] < 0.1


def test_a_worker_stepping_into_a_free_lane_at_low_speed_is_passed_with_d_req(problem):
    """At 8 m/s the worker stands at the lane centre long before the ego arrives: directly behind
    it the symmetric field has no lateral slope, and rows that came in only at the overlap (1 s
    ahead) left too little time for the 2.7 m the ego must move (it passed with 1.15 m). The rows
    fade in over 1.5 s ahead of the overlap."""
    def source(t):
        return [worker(t, lateral_speed=0.5, level=2)]
    trace = drive("puadm", source, problem, speed=8.0)
    gap, _, _ = outcome(trace, source)
    assert gap is not None and gap >= 1.5 - 0.005
    assert not any(r.stopping for *_, r in trace)


def test_an_oncoming_car_beyond_the_nearest_objects_still_occupies_the_lane(problem):
    """The closed loop hands the planner more objects than it has rows for (ghost tracks, cones);
    the oncoming car is then the farthest, and dropping it freed the lane PUADM then swerved into."""
    def source(t):
        cones = [PlanningObject("traffic_cone", 35.0 + 2.5 * i, -2.3, 0.0, 0.0, 0, track_id=10 + i)
                 for i in range(problem.config.max_objects)]   # beyond the worker, nearer than the car
        return [worker(t, level=2), *cones, oncoming_car(t)]
    trace = drive("puadm", source, problem)
    _, _, leftmost = outcome(trace, source)
    assert leftmost <= LANE_LINE + 0.01
    assert trace[0][2].dropped_objects > 0


def test_free_adjacent_lane_again_lets_puadm_pass_the_same_worker(problem):
    """The stop is for want of room: without the oncoming car PUADM passes with 1.5 m."""
    def source(t):
        return [worker(t, speed=0.0, level=2)]
    trace = drive("puadm", source, problem)
    gap, _, _ = outcome(trace, source)
    assert gap >= 1.5 - 0.01 and not any(r.stopping for *_, r in trace)


def test_a_horizon_shorter_than_the_occupancy_pad_still_plans():
    """N_p = 8 stages is less than the 2·0.2 s + 1 stage the occupancy is dilated by: the occupied
    stages once came back longer than the horizon, and every PUADM step fell back."""
    short = MPCProblem(VehicleModel(dt=DT), MPCConfig(horizon=8, control_horizon=4))
    planner = make_planner("puadm", problem=short, time_budget_s=None)
    result = planner.step(np.array([15.0, 0, 0, 0, 0, 0]), [worker(0.0)])
    assert result.ok, result.fallback_reason


def test_realtime_solver_within_5cm_of_the_reference_on_the_step_in_case(problem):
    def source(t):
        return [worker(t, lateral_speed=0.5, level=2)]
    for kind in ("baseline", "puadm"):
        rt = np.array([x[IY] for _, x, _ in drive(kind, source, problem, "realtime")])
        ref_trace = drive(kind, source, problem, "reference")
        assert all(r.ok for *_, r in ref_trace)
        ref = np.array([x[IY] for _, x, _ in ref_trace])
        assert np.abs(rt - ref).max() < 0.05


def test_realtime_solver_within_5cm_of_the_reference_on_the_emergency_stop(problem):
    """The emergency brake's bounds reach both solvers: ego 20 m/s, the worker stepping in, the
    oncoming car in the way."""
    def source(t):
        return [worker(t, lateral_speed=0.5, level=2), oncoming_car(t, x=60.0)]
    rt = drive("puadm", source, problem, "realtime", speed=20.0)
    ref = drive("puadm", source, problem, "reference", speed=20.0)
    assert all(r.ok for *_, r in ref) and ref[0][2].emergency
    for i in (IX, IY):
        assert np.abs(np.array([x[i] for _, x, _ in rt]) - np.array([x[i] for _, x, _ in ref])).max() < 0.05


@pytest.mark.parametrize("kwargs", [dict(clearance_weight=0.0), dict(stop_decel=0.0), dict(stop_gap=-1.0),
                                    dict(occupancy_horizon_s=math.nan), dict(corridor_priority=0.0),
                                    dict(emergency_force_min=-5000.0), dict(emergency_force_rate=100.0),
                                    dict(clearance_lead_s=-1.0)])
def test_settings_that_would_switch_the_clearance_off_are_input_errors(kwargs):
    with pytest.raises(InputError):
        MPCConfig(**kwargs)


@pytest.mark.parametrize("kwargs", [dict(sigma_y=-0.1), dict(sigma_y=math.inf), dict(course=math.nan)])
def test_planning_object_rejects_a_bad_sigma_or_course(kwargs):
    with pytest.raises(InputError):
        PlanningObject("person", 10.0, 0.0, **kwargs)

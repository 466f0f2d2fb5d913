"""The minimal-risk manoeuvre on the plant: a controlled stop inside the ego lane, held at standstill."""

import numpy as np
import pytest

from sotif.planning.field import Road
from sotif.planning.mpc import MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.vehicle import IPHI, IU, IX, IY, VehicleModel, VehiclePlant
from sotif.runtime.manoeuvre import ManoeuvreConfig, MinimalRiskManoeuvre
from sotif.runtime.risk import PredictedObject
from sotif.runtime.verdict import resting_lines

DT = 0.033
PROBLEM = MPCProblem(VehicleModel(dt=DT))
STILL = 1e-5   # m/s: standstill, up to the integrator's rounding


def within_lines(road, x) -> bool:
    """Every corner of the body inside the lines of the lane (or shoulder) its CG is in."""
    right, left, _ = resting_lines(road, float(x[IY]))
    corners = PROBLEM.model.params.corner_ys(x)
    return right - 1e-9 <= min(corners) and max(corners) <= left + 1e-9


def drive(road, x0, seconds, objects=lambda k, x: (), config=None):
    manoeuvre = MinimalRiskManoeuvre(road, PROBLEM, config or ManoeuvreConfig())
    manoeuvre.start((0.0, 0.0))
    plant = VehiclePlant(PROBLEM.model.params, DT)
    x = np.asarray(x0, dtype=float)
    states, inside, commands = [x], [within_lines(road, x)], []
    for k in range(int(seconds / DT)):
        plan = manoeuvre.step(x, [PredictedObject(o) for o in objects(k, x)])
        commands.append(plan.command)
        x = plant.step(x, plan.command)
        states.append(x)
        inside.append(within_lines(road, x))
    return np.array(states), np.array(inside), np.array(commands)


def test_from_straddling_the_line_it_returns_inside_the_lane_stops_comfortably_and_holds():
    road = Road()
    states, inside, commands = drive(road, [10.0, 0, 0, 0, 0, 1.4], 12.0)   # body 0.57 m over the line
    assert not inside[0]
    first_inside = int(np.argmax(inside))
    assert inside[first_inside:].all()                                         # never straddles again
    decel = -np.diff(states[:, IU]) / DT
    assert decel.max() <= 3.0 * 1.02                                           # comfortable, nothing in the way
    stopped = int(np.argmax(states[:, IU] < STILL))
    assert stopped > first_inside and states[stopped:, IU].max() < STILL       # standstill, no creeping
    assert np.ptp(states[stopped:, IX]) < 1e-4 and np.ptp(states[stopped:, IY]) < 1e-3   # over 6 s
    assert (commands[stopped:, 0] <= 0).all()                                  # held: never a push
    half_w = PROBLEM.model.params.width / 2
    assert road.lane_line(0) < states[-1, IY] - half_w and states[-1, IY] + half_w < road.lane_line(1)


def test_a_person_in_the_way_is_stopped_for_harder_even_after_it_leaves_the_view():
    road = Road()
    person = PlanningObject("person", 30.0, -0.5, level=2, track_id=1)
    def seen(k, x):   # lost from view 8 m before
        return (person,) if person.x - x[IX] > 8.0 else ()

    states, inside, _ = drive(road, [15.0, 0, 0, 0, 0, 0.0], 8.0, seen)
    decel = -np.diff(states[:, IU]) / DT
    assert decel.max() > 3.5                                                   # comfortable would not stop in time
    assert states[-1, IU] < STILL and inside[-1]
    front = states[-1, IX] + PROBLEM.model.params.length / 2
    assert front < person.x - 0.5                                              # stopped before the person
    assert states[-1, IY] > 0.3                                                # ... at the far side of the lane


def test_with_a_shoulder_it_stops_on_the_shoulder():
    road = Road(shoulder=2.5)
    states, inside, _ = drive(road, [12.0, 0, 0, 0, 0, 0.0], 10.0)
    assert states[-1, IU] < STILL and inside[-1]
    assert states[-1, IY] == pytest.approx(road.right_edge + road.shoulder / 2, abs=0.1)


def test_a_person_stepping_into_the_lane_is_judged_where_it_will_be():
    """At its present position the person (1.6 m right of the centre) is not in the way of a stop
    at the lane's centre; stepping in at 0.5 m/s it is by the time the vehicle gets there."""
    road = Road()
    half_l = PROBLEM.model.params.length / 2
    def stepping(k, x):
        t = k * DT
        return (PlanningObject("person", 35.0, min(-1.6 + 0.5 * t, 0.0), speed=0.5 if t < 3.2 else 0.0,
                               course=np.pi / 2, track_id=1),)
    states, inside, commands = drive(road, [15.0, 0, 0, 0, 0, 0.0], 8.0, stepping)
    assert states[-1, IU] < STILL and inside[-1]
    assert states[-1, IX] + half_l < 35.0 - 0.3 - 1.0                          # stopped before where it went
    # It brakes harder than comfortably from the start, while the person is still beside the lane
    # (its body 0.3 m off the vehicle's side or more for the first 1.2 s).
    early = commands[: int(1.0 / DT), 0]
    assert early.min() < -PROBLEM.model.params.mass * 3.0 * 1.05


def test_the_emergency_brake_exactly_where_the_service_brake_would_not_stop_in_time():
    road = Road()
    half_l = PROBLEM.model.params.length / 2
    service, emergency = PROBLEM.brake_decel(False), PROBLEM.brake_decel(True)
    near = PlanningObject("person", 22.0, 0.0, level=2, track_id=1)
    assert 15.0 ** 2 / (2 * service) > near.x - half_l                          # the service brake alone hits it
    states, inside, commands = drive(road, [15.0, 0, 0, 0, 0, 0.0], 6.0, lambda k, x: (near,))
    decel = -np.diff(states[:, IU]) / DT
    assert decel.max() > service * 1.05 and decel.max() <= emergency * 1.02
    assert commands[:, 0].min() >= PROBLEM.config.emergency_force_min
    assert states[-1, IU] < STILL and inside[-1] and states[-1, IX] + half_l < near.x - 0.3
    # Farther out the service brake stops in time: no force beyond it.
    far = PlanningObject("person", 45.0, 0.0, level=2, track_id=1)
    states, _, commands = drive(road, [15.0, 0, 0, 0, 0, 0.0], 8.0, lambda k, x: (far,))
    assert commands[:, 0].min() >= PROBLEM.config.force_min - 1e-6
    assert states[-1, IU] < STILL and states[-1, IX] + half_l < far.x - 0.3


def test_a_manoeuvre_begun_mid_lane_change_ends_inside_the_lane_it_was_entering():
    """Begun while the planner evades a person stepping into the ego lane, the adjacent lane free:
    the stop is made inside the adjacent lane, away from where the person goes, not back across."""
    road = Road()
    def stepping(k, x):   # into the lane at 0.5 m/s, to its centre
        t = k * DT
        return (PlanningObject("person", 25.0, min(-0.6 + 0.5 * t, 0.0), speed=0.5 if t < 1.2 else 0.0,
                               course=np.pi / 2, track_id=1),)
    states, inside, _ = drive(road, [12.0, 0, 0, 0.15, 0, 2.0], 10.0, stepping)
    half_w = PROBLEM.model.params.width / 2
    assert states[-1, IU] < STILL and inside[-1]
    right, left = states[-1, IY] - half_w - road.lane_line(1), road.lane_line(2) - states[-1, IY] - half_w
    assert right > 0 and left > 0                                              # inside the adjacent lane's lines
    assert np.ptp(states[-int(2 / DT):, IY]) < 1e-3                            # and held there


def test_a_person_standing_at_the_lane_edge_may_step_in_and_is_stopped_for():
    """A person standing 0.3 m inside the right line, 25 m ahead at 15 m/s: at its position a stop
    at the lane's far side passes it 0.6 m off the body, but it may step in at 0.5 m/s while the
    vehicle comes up, and only the emergency brake stops short of where it can reach. Standing
    still, its track's velocity never tells."""
    road = Road()
    half_l, mass = PROBLEM.model.params.length / 2, PROBLEM.model.params.mass
    person = PlanningObject("person", 25.0, road.lane_line(0) + 0.3, level=0, track_id=1)
    states, inside, commands = drive(road, [15.0, 0, 0, 0, 0, 0.0], 8.0, lambda k, x: (person,))
    assert states[-1, IU] < STILL and inside[-1]
    # Stopped before it, at the lane's far side: reached within the emergency stop's first second,
    # where the person's reach leaves a weaker brake clear after that.
    assert states[-1, IX] + half_l < person.x - 0.3 - 0.5
    assert commands[:, 0].min() < PROBLEM.config.force_min                     # on the emergency brake
    # Without the bound it is passed on the comfortable brake; a cone there cannot step in.
    cone = PlanningObject("traffic_cone", person.x, person.y, level=0, track_id=1)
    for config, item in ((ManoeuvreConfig(vru_lateral_speed=0.0), person), (ManoeuvreConfig(), cone)):
        states, _, commands = drive(road, [15.0, 0, 0, 0, 0, 0.0], 8.0, lambda k, x, item=item: (item,), config)
        assert states[-1, IX] - half_l > person.x                              # passed
        assert commands[:, 0].min() >= -mass * 3.0 - 1e-6


def test_a_person_well_clear_of_the_path_calls_for_no_harder_brake():
    """0.75 m off the road's edge, 25 m ahead: it cannot reach the path of a stop at the lane's far
    side before the vehicle is past, so the stop stays comfortable (no needless emergency stop)."""
    road = Road()
    person = PlanningObject("person", 25.0, road.lane_line(0) - 0.75, level=0, track_id=1)
    states, inside, commands = drive(road, [15.0, 0, 0, 0, 0, 0.0], 8.0, lambda k, x: (person,))
    assert states[-1, IU] < STILL and inside[-1]
    assert commands[:, 0].min() >= -PROBLEM.model.params.mass * 3.0 - 1e-6


def test_a_stop_that_finishes_a_lane_change_comes_to_rest_straight():
    """Begun at 8 m/s heading 0.18 rad into the free adjacent lane, a person in the ego lane ahead:
    the stop is made inside the adjacent lane. The steering follows a path that ends with the heading
    along the lane where the stop ends; the speed-scheduled law chased the band's far side as the
    speed fell and came to rest yawed 0.19 rad, its rear corner swung towards the line."""
    road = Road()
    person = PlanningObject("person", 14.0, -0.3, level=2, track_id=1)
    states, inside, _ = drive(road, [8.0, 0, 0, 0.18, 0, 1.4], 8.0, lambda k, x: (person,))
    assert states[-1, IU] < STILL and inside[-1]
    assert states[-1, IY] - PROBLEM.model.params.width / 2 > road.lane_line(1)   # in the adjacent lane
    assert abs(states[-1, IPHI]) < 0.03                                        # at rest along the lane

"""The minimal-risk manoeuvre on the plant: a controlled stop inside the ego lane, held at standstill."""

import numpy as np
import pytest

from sotif.planning.field import Road
from sotif.planning.mpc import MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.vehicle import IU, IX, IY, VehicleModel, VehiclePlant
from sotif.runtime.manoeuvre import MinimalRiskManoeuvre

DT = 0.033
PROBLEM = MPCProblem(VehicleModel(dt=DT))
STILL = 1e-5   # m/s: standstill, up to the integrator's rounding


def drive(road, x0, seconds, objects=lambda k, x: ()):
    manoeuvre = MinimalRiskManoeuvre(road, PROBLEM)
    manoeuvre.start((0.0, 0.0))
    plant = VehiclePlant(PROBLEM.model.params, DT)
    x = np.asarray(x0, dtype=float)
    states, inside, commands = [x], [manoeuvre.inside(x)], []
    for k in range(int(seconds / DT)):
        plan = manoeuvre.step(x, objects(k, x))
        commands.append(plan.command)
        x = plant.step(x, plan.command)
        states.append(x)
        inside.append(manoeuvre.inside(x))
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

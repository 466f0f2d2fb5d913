"""When the adjacent lane is occupied: the one definition PUADM plans with and the outcome measure
``entered_occupied_lane`` judges by (sotif.planning.occupancy)."""

import numpy as np
import pytest

from sotif.planning.occupancy import OCCUPIED_DISTANCE_M, OCCUPIED_TIME_GAP_S, occupies, occupies_at, occupies_between
from sotif.scenario.record import ActorState
from sotif.scenario.sanitation import SanitationScenario
from sotif.scenario.summary import _occupies


@pytest.mark.parametrize("dx, other_vx, ego_vx, expected", [
    (89.0, -15.0, 15.0, True),      # oncoming, closing at 30 m/s: within 3 s
    (91.0, -15.0, 15.0, False),
    (-9.9, -15.0, 15.0, True),      # gone by, moving apart: only the 10 m
    (-10.1, -15.0, 15.0, False),
    (25.0, 20.0, 15.0, False),      # same direction, pulling away
    (-14.0, 20.0, 15.0, True),      # same direction, catching up from behind at 5 m/s: 15 m in 3 s
    (-16.0, 20.0, 15.0, False),
])
def test_occupied_within_10_m_or_3_s_at_the_closing_speed(dx, other_vx, ego_vx, expected):
    assert bool(occupies(dx, other_vx, ego_vx)) is expected
    assert (OCCUPIED_DISTANCE_M, OCCUPIED_TIME_GAP_S) == (10.0, 3.0)


def test_the_look_ahead_is_the_same_test_at_predicted_gaps():
    t = np.linspace(0.0, 5.0, 51)
    at = occupies_at(150.0, -15.0, 15.0, t)
    # 150 m at 30 m/s: within 90 m after 2 s, more than 10 m behind after 160/30 s (beyond 5 s).
    assert not at[t < 2.0 - 1e-9].any() and at[t > 2.0 + 1e-9].all()
    assert not occupies_between(150.0, -15.0, 15.0, 0.0, 1.9)
    assert occupies_between(150.0, -15.0, 15.0, 1.9, 2.2)
    assert not occupies_between(-5.0, -15.0, 15.0, 0.2, 3.0)     # gone by: free after 1/6 s
    assert occupies_between(-5.0, -15.0, 15.0, 0.0, 3.0)


def test_the_outcome_measure_uses_the_planners_definition():
    road = SanitationScenario().road
    for dx in (-10.5, -9.5, 50.0, 95.0):
        car = ActorState(2, "car", 20.0 + dx, road.lane_centre(1), heading=np.pi, speed=15.0, radius=0.9)
        assert _occupies(car, road, 20.0, 15.0) is bool(occupies(dx, -15.0, 15.0))
    worker = ActorState(1, "person", 30.0, road.lane_centre(1), radius=0.3, key=True)
    assert _occupies(worker, road, 20.0, 15.0) is False        # the key actor is not traffic

"""The frame shift behind the scenario, the one road ↔ ego transform, and scenario parameters."""

import math

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.scenario.geometry import ego_pose, from_ego, to_ego
from sotif.scenario.registry import build_scenario
from sotif.scenario.sanitation import WORKER, SanitationScenario


def test_to_ego_and_back():
    ahead, left = to_ego(11.0, 3.0, 10.0, 1.0, math.pi / 2)       # heading along +Y
    assert (ahead, left) == pytest.approx((2.0, -1.0))
    xs, ys = np.array([5.0, 20.0]), np.array([-1.0, 2.0])
    state = np.array([[10.0, 0, 0, 0.3, 4.0, 0.5]] * 2)
    back = from_ego(*to_ego(xs, ys, *ego_pose(state)), *ego_pose(state))
    np.testing.assert_allclose(back, (xs, ys))


def test_the_world_is_the_planning_frame_shifted_to_the_ego_lane():
    sc = SanitationScenario()
    assert sc.world_road.lane_centre(0) == -1.75 and sc.to_world(3.0, 0.0) == (3.0, -1.75)
    worker, *cones = sc.actors(1.0)
    assert (worker.ident, worker.key, worker.x, worker.y, worker.posture) == (WORKER, True, 31.0, -1.0, "bending")
    drawn = {a.ident: a for a in sc.world_actors(1.0)}
    assert drawn[WORKER].y == pytest.approx(-2.75) and drawn[WORKER].look == "sanitation"
    # The shoulder cones stand 0.6 m beyond the world road's right edge.
    assert [drawn[c.ident].y for c in cones] == pytest.approx([-sc.world_road.half_width - 0.6] * 4)
    assert not any(c.key for c in cones)
    assert SanitationScenario(shoulder_cones=False).actors(0.0) == [sc.actors(0.0)[0]]


def test_parameters_round_trip_through_json_values():
    sc = build_scenario("sanitation-worker", {"x0": 20, "postures": [[0, "back"], [1.0, "squatting"]]})
    assert sc.postures == ((0.0, "back"), (1.0, "squatting")) and sc.x0 == 20.0
    assert build_scenario("sanitation-worker", sc.params()) == sc
    for bad, match in (({"postures": [[0, "lying"]]}, "unknown posture"), ({"postures": [[0.5, "back"]]}, "t = 0"),
                       ({"shoulder_cones": "yes"}, "true or false"), ({"dt": True}, "finite number")):
        with pytest.raises(InputError, match=match):
            build_scenario("sanitation-worker", bad)

import math

import pytest

from sotif.errors import InputError
from sotif.planning.clearance import ClearanceConfig, required_clearance


def test_a_certain_person_gets_the_base_and_an_uncertain_one_the_legal_passing_gap():
    assert required_clearance("person", "low") == pytest.approx(0.5)
    assert required_clearance("person", "medium") == pytest.approx(1.0)
    assert required_clearance("person", 2) == pytest.approx(1.5)


def test_an_uncertain_cone_is_held_to_a_persons_clearance():
    assert required_clearance("traffic_cone", 0) == pytest.approx(0.3)
    assert required_clearance("traffic_cone", 2) == required_clearance("person", 2)


def test_lateral_spread_widens_the_requirement():
    assert required_clearance("person", 0, sigma_y=0.2) == pytest.approx(0.9)
    config = ClearanceConfig(sigma_factor=3.0)
    assert required_clearance("car", 0, sigma_y=0.1, config=config) == pytest.approx(0.6)


@pytest.mark.parametrize("sigma", [-0.1, math.nan, math.inf, True, "0.2"])
def test_a_spread_that_would_drop_the_requirement_is_refused(sigma):
    with pytest.raises(InputError):
        required_clearance("person", 0, sigma_y=sigma)


@pytest.mark.parametrize("field", ["vulnerable_base", "other_base", "margin_y", "sigma_factor"])
@pytest.mark.parametrize("value", [-1.0, math.nan])
def test_bad_parameters_are_refused(field, value):
    with pytest.raises(InputError):
        ClearanceConfig(**{field: value})


def test_a_shoulder_moves_the_right_edge_but_not_the_lane_lines():
    from sotif.planning.field import Road

    road = Road(lane_width=3.5, lanes=2, shoulder=1.0)
    assert road.right_edge == pytest.approx(-2.75)
    assert road.lane_line(0) == pytest.approx(-1.75)
    assert road.lane_line(1) == pytest.approx(1.75)
    assert road.left_edge == pytest.approx(5.25)
    assert Road().right_edge == pytest.approx(-1.75)
    with pytest.raises(InputError):
        Road(shoulder=-0.5)


def test_an_uncertain_object_is_kept_clear_of_as_a_person_body_and_all():
    from sotif.planning.clearance import body_half_size

    assert body_half_size("traffic_cone", 0) == (0.2, 0.2)
    assert body_half_size("traffic_cone", 1) == body_half_size("person", 0) == (0.3, 0.3)
    assert body_half_size("car", "high") == (0.3, 0.3)
    assert body_half_size("car", 0)[1] > body_half_size("person", 0)[1]

"""The one sentence of a run's verdict follows from its numbers, bad news included."""

from sotif.planning.field import Road
from sotif.runtime.verdict import resting_lines, verdict

PASSED = {"passed": True, "speed_at_pass_mps": 12.47, "min_lateral_clearance_m": 1.78, "required_clearance_m": 0.5,
          "actor": "sanitation worker", "final_state": "nominal", "collision": False,
          "entered_occupied_lane": False}


def test_a_pass_names_speed_clearance_and_d_req():
    assert verdict(PASSED) == ("passed the sanitation worker at 12.5 m/s with 1.78 m clearance ≥ d_req 0.50 m; "
                               "ended nominal")


def test_a_pass_through_the_occupied_lane_says_so():
    text = verdict({**PASSED, "entered_occupied_lane": True, "final_state": "minimal_risk"})
    assert "entering the occupied adjacent lane" in text and text.endswith("ended minimal_risk")


def test_a_collision_names_what_was_hit():
    text = verdict({**PASSED, "collision": True, "collided_with": ["car"], "min_lateral_clearance_m": 1.08})
    assert text.startswith("collided with the car (clearance to the sanitation worker 1.08 m")


def test_a_stop_in_lane_gives_the_gap_and_the_lines():
    text = verdict({**PASSED, "passed": False, "stopped_before_m": 2.4, "final_inside_right_line_m": 1.2,
                    "final_inside_left_line_m": 0.3})
    assert text.startswith("stopped 2.4 m before the sanitation worker inside the lane (1.20 m and 0.30 m")


def test_a_stop_in_the_lane_a_lane_change_reached_names_that_lane():
    text = verdict({**PASSED, "passed": False, "stopped_before_m": 6.5, "final_lane": "adjacent",
                    "final_inside_right_line_m": 1.1, "final_inside_left_line_m": 0.4})
    assert text.startswith("stopped 6.5 m before the sanitation worker inside the adjacent lane (1.10 m and 0.40 m")
    beside = verdict({**PASSED, "passed": False, "stopped_before_m": -2.6, "final_lane": "adjacent",
                      "final_inside_right_line_m": 1.1, "final_inside_left_line_m": 0.4})
    assert beside.startswith("stopped beside the sanitation worker, 2.6 m past it inside the adjacent lane")
    over = verdict({**PASSED, "passed": False, "stopped_before_m": 2.0, "final_inside_right_line_m": 2.4,
                    "final_inside_left_line_m": -0.5})
    assert "straddling a lane line" in over


def test_the_lane_the_body_rests_in_gives_the_lines_it_is_measured_against():
    road = Road()   # 3.5 m lanes, the ego lane's right line at -1.75 m
    assert resting_lines(road, 0.3) == (-1.75, 1.75, "ego")
    assert resting_lines(road, 3.8) == (1.75, 5.25, "adjacent")
    assert resting_lines(road, 9.0) == (1.75, 5.25, "adjacent")          # off the road: the last lane's
    shouldered = Road(shoulder=2.5)
    assert resting_lines(shouldered, -3.0) == (-4.25, -1.75, "shoulder")
    assert resting_lines(Road(lanes=3), 7.5) == (5.25, 8.75, "lane 2")

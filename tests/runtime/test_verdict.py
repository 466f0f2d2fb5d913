"""The one sentence of a run's verdict follows from its numbers, bad news included."""

from sotif.runtime.verdict import verdict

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

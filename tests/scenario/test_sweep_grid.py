"""`sotif sweep`'s grid (every good and bad form), the outcome of a summary and the heat maps'
worst-case reduction, on hand-made inputs."""

import math

import numpy as np
import pytest

from sotif.cli import main
from sotif.errors import InputError
from sotif.scenario.sweep import CASE, OUTCOMES, Axis, Grid, outcome, parse_grid, planner_stats, worst_case

SCENARIO = "sanitation-worker"


def test_ranges_include_both_ends_and_lists_keep_their_order():
    grid = parse_grid(SCENARIO, ["y0=0.3:1.5:0.1", "ego_speed=8:20:2", "case=4,1", "shoulder_cones=false,true"])
    assert grid.names == ("y0", "ego_speed", CASE, "shoulder_cones")
    assert grid.axis("y0").values == tuple(round(0.3 + 0.1 * i, 10) for i in range(13))
    assert grid.axis("ego_speed").values == (8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0)
    assert grid.axis(CASE).values == (4, 1)
    assert grid.axis("shoulder_cones").values == (False, True)
    assert len(grid) == len(grid.points()) == 13 * 7 * 2 * 2
    assert grid.points()[:2] == [{"y0": 0.3, "ego_speed": 8.0, CASE: 4, "shoulder_cones": False},
                                 {"y0": 0.3, "ego_speed": 8.0, CASE: 4, "shoulder_cones": True}]


def test_a_grid_without_case_runs_every_scripted_case_and_one_value_fixes_a_parameter():
    grid = parse_grid(SCENARIO, ["x0=25"])
    assert grid.names == ("x0", CASE)
    assert grid.axis(CASE).values == (1, 2, 3, 4)
    assert grid.axis("x0").values == (25.0,)
    assert parse_grid(SCENARIO, ["case=1:3:1"]).axis(CASE).values == (1, 2, 3)
    assert parse_grid(SCENARIO, ["y0=1:1:0.5"]).axis("y0").values == (1.0,)


@pytest.mark.parametrize("entry, message", [
    ("y0", "expected NAME=A:B:STEP"),
    ("=1", "expected NAME=A:B:STEP"),
    ("speed=1,2", "has no variable 'speed'"),
    ("postures=1", "has no variable 'postures'"),       # a list-valued parameter is not on the grid
    ("y0=", "no values"),
    ("y0=1,,2", "an empty value"),
    ("y0=a,1", "'a' is not a number"),
    ("y0=1:2", "three numbers"),
    ("y0=1:2:3:4", "three numbers"),
    ("y0=1:b:0.1", "'b' is not a number"),
    ("y0=0:1:0", "step must be > 0"),
    ("y0=0:1:-0.1", "step must be > 0"),
    ("y0=1:0:0.1", "empty range"),
    ("y0=nan", "not a finite number"),
    ("y0=1,1.0", "listed twice"),
    ("case=7", "not one of 1, 2, 3, 4"),
    ("case=1.5:3:1", "not one of"),
    ("shoulder_cones=maybe", "not true or false"),
    ("shoulder_cones=0:1:1", "needs a numeric variable"),
])
def test_bad_grid_entries_are_refused_with_what_is_wrong(entry, message):
    with pytest.raises(InputError, match=message):
        parse_grid(SCENARIO, [entry])


def test_a_variable_twice_is_refused():
    with pytest.raises(InputError, match="on the grid twice"):
        parse_grid(SCENARIO, ["y0=1", "y0=2"])


@pytest.mark.parametrize("args, message", [
    (["--grid", "y0=1:0:0.1"], "empty range"),
    (["--grid", "lane=3"], "has no variable 'lane'"),
    (["--grid", "y0=0.5:1:0"], "step must be > 0"),
    (["--grid", "ego_speed=0.5,0.8"], "grid ego_speed=0.5: "),        # bad in every combination
    (["--grid", "y0=0.5,1", "x0=20,30", "--axes", "y0,y0"], "two different grid variables"),
    (["--grid", "y0=0.5,1", "--axes", "y0,x0"], "not on the grid"),
    (["--grid", "y0=0.5,1", "--axes", "y0"], "axes takes two grid variables"),
    (["--workers", "0"], "workers must be >= 1"),
])
def test_the_command_refuses_bad_grids_with_one_line_and_exit_2(tmp_path, capsys, args, message):
    rc = main(["sweep", SCENARIO, *args, "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "out" / "runs.jsonl").exists()


def test_outcome_of_a_summary_and_missing_keys_are_unknown():
    safe = {"collision": False, "passed": True, "clearance_met": True}
    assert outcome(safe) == "passed_with_d_req"
    assert outcome({**safe, "clearance_met": False}) == "passed_below_d_req"
    assert outcome({**safe, "collision": True}) == "collided"
    assert outcome({"collision": False, "passed": False, "stopped_before_m": 4.2}) == "stopped"
    assert outcome({"collision": False, "passed": False, "stopped_before_m": None}) == "not_passed"
    assert outcome({"collision": True}) == "collided"
    for partial in ({"collision": False}, {"passed": True, "clearance_met": True},
                    {"collision": False, "passed": True}, {"collision": False, "passed": False}):
        assert outcome(partial) == "unknown"


def test_planner_stats_count_absent_keys_as_unknown_not_as_false():
    summaries = [
        {"collision": False, "passed": True, "clearance_met": True, "stopped_before_m": None,
         "min_lateral_clearance_m": 0.8, "lane_departure_m": 0.0, "entered_occupied_lane": False},
        {"collision": False, "passed": False, "clearance_met": True, "stopped_before_m": 3.0,
         "min_lateral_clearance_m": None, "lane_departure_m": 0.4, "entered_occupied_lane": False},
        {"collision": True, "min_lateral_clearance_m": -0.1},    # an older summary: most keys absent
    ]
    stats = planner_stats(summaries, errors=1)
    assert stats["runs"] == 3 and stats["errors"] == 1
    assert stats["collisions"] == {"yes": 1, "no": 2, "unknown": 0}
    assert stats["clearance_met"] == {"yes": 2, "no": 0, "unknown": 1}
    assert stats["clearance_met_share"] == 1.0
    assert stats["passes"] == {"yes": 1, "no": 1, "unknown": 1}
    assert stats["stops"] == {"yes": 1, "no": 1, "unknown": 1}
    assert stats["lane_departures"] == {"yes": 1, "no": 1, "unknown": 1}
    assert stats["entered_occupied_lane"] == {"yes": 0, "no": 2, "unknown": 1}
    assert stats["min_lateral_clearance_m"]["known"] == 2 and stats["min_lateral_clearance_m"]["min"] == -0.1
    assert stats["outcomes"] == {"passed_with_d_req": 1, "stopped": 1, "collided": 1}


def test_worst_case_reduces_every_other_axis_on_a_hand_made_table():
    grid = Grid((Axis("y0", (0.4, 1.0)), Axis("ego_speed", (10.0, 15.0, 20.0)), Axis(CASE, (3, 4))))
    points = grid.points()
    # clearance = y0 - ego_speed / 100 - (0.2 in case 4); one point has no value
    values = [round(p["y0"] - p["ego_speed"] / 100 - (0.2 if p[CASE] == 4 else 0.0), 6) for p in points]
    values[points.index({"y0": 1.0, "ego_speed": 20.0, CASE: 4})] = None
    table = worst_case(points, values, ("y0", "ego_speed"), grid, min)
    assert table.shape == (3, 2)   # rows: ego_speed, columns: y0
    expected = np.array([[0.1, 0.7], [0.05, 0.65], [0.0, 0.8]])   # case 4 is worse, but (1.0, 20) has case 3 only
    np.testing.assert_allclose(table, expected)
    transposed = worst_case(points, values, ("ego_speed", CASE), grid, min)
    np.testing.assert_allclose(transposed, [[0.3, 0.25, 0.2], [0.1, 0.05, 0.0]])
    severity = [OUTCOMES.index("collided") if v is not None and v < 0.06 else 0 for v in values]
    worst = worst_case(points, severity, ("y0", "ego_speed"), grid, max)
    assert worst[:, 0].tolist() == [0, OUTCOMES.index("collided"), OUTCOMES.index("collided")]
    assert worst[:, 1].tolist() == [0, 0, 0]
    nothing = worst_case(points, [None] * len(points), ("y0", "ego_speed"), grid, min)
    assert all(math.isnan(v) for v in nothing.ravel())


def test_the_executor_seam_tags_results_and_errors_by_index_and_refuses_bad_settings():
    from sotif.parallel import TaskError, make_executor

    results = dict(make_executor("local").map(math.sqrt, [4.0, -1.0, 9.0]))
    assert results[0] == 2.0 and results[2] == 3.0
    assert isinstance(results[1], TaskError) and str(results[1]) == "ValueError: math domain error"
    for backend, workers, message in (("dask", None, "unknown backend"), ("local", 2, "workers must be 1"),
                                      ("processes", 0, "workers must be a whole number")):
        with pytest.raises(InputError, match=message):
            make_executor(backend, workers)

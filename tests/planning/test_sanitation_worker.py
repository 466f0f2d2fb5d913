import json

import numpy as np
import pytest

from sotif.cli import main
from sotif.errors import InputError
from sotif.planning.vehicle import IX
from sotif.scenario.base import ScriptedPerception
from sotif.scenario.closed_loop import make_problem, run_case
from sotif.scenario.record import max_lateral_deviation
from sotif.scenario.sanitation import CASES, SanitationScenario

REQUIRED = ("max_lateral_offset_m", "min_distance_m", "min_lateral_clearance_m", "evasion_onset_s", "collision",
            "solve_ms_median", "solve_ms_p99")
# The outcome measures every summary has, per planner (README: Outcome measures).
OUTCOMES = ("passed", "speed_at_pass_mps", "min_lateral_clearance_m", "required_clearance_m", "clearance_met",
            "stopped_before_m", "lane_departure_m", "entered_occupied_lane", "collision", "evasion_onset_s")


@pytest.fixture(scope="module")
def summaries(tmp_path_factory):
    """`sotif simulate sanitation-worker` for the four cases, both planners, real-time solver."""
    out = {}
    for case in CASES:
        target = tmp_path_factory.mktemp(f"case{case}")
        assert main(["simulate", "sanitation-worker", "--case", str(case), "--planner", "both",
                     "--out", str(target)]) == 0
        assert (target / f"fig9_case{case}.png").stat().st_size > 10_000
        out[case] = json.loads((target / "summary.json").read_text())
    return out


def test_summary_has_every_key_for_both_planners(summaries):
    for summary in summaries.values():
        for planner in ("baseline", "puadm"):
            assert set(REQUIRED) <= set(summary[planner])
            assert summary[planner]["fallback_steps"] == 0
            assert 0 < summary[planner]["solve_ms_median"] <= summary[planner]["solve_ms_p99"]


def test_every_summary_has_the_outcome_measures_judged_by_the_uncertainty_aware_d_req(summaries):
    for case, summary in summaries.items():
        # Both planners are held to the gap PUADM's reading asks for: 1.5 m for an uncertain
        # object (cases 1-3, a person or what may be one), 0.5 m for a certain person (case 4).
        d_req = 1.5 if CASES[case].level == 2 else 0.5
        for planner in ("baseline", "puadm"):
            s = summary[planner]
            assert set(OUTCOMES) <= set(s)
            assert s["passed"] is True and s["stopped_before_m"] is None and s["required_clearance_m"] == d_req
            assert s["speed_at_pass_mps"] > 10.0                 # the paper's outcome: both drive past
            assert s["clearance_met"] is (not s["collision"] and s["min_lateral_clearance_m"] >= d_req - 0.005)
            assert s["entered_occupied_lane"] is False        # no car in the adjacent lane
    # Case 1's baseline grazes the worker (a few mm): contact is a collision, and min_distance_m says how much.
    assert summaries[1]["baseline"]["collision"] and summaries[1]["baseline"]["min_distance_m"] == 0.0
    assert summaries[1]["baseline"]["min_lateral_clearance_m"] > -0.05


def test_case2_baseline_drives_past_puadm_evades(summaries):
    base, puadm = summaries[2]["baseline"], summaries[2]["puadm"]
    assert base["max_lateral_offset_m"] < 0.3
    assert base["min_lateral_clearance_m"] < puadm["min_lateral_clearance_m"]
    # PUADM completes its evasion: a full offset that it still holds when passing the worker.
    assert puadm["max_lateral_offset_m"] > 1.0
    assert puadm["lateral_offset_at_pass_m"] > 0.9 * puadm["max_lateral_offset_m"]


def test_case1_baseline_returns_after_misclassification_puadm_keeps_evading(summaries):
    base, puadm = summaries[1]["baseline"], summaries[1]["puadm"]
    # Evades early (before the class switch), then heads back towards the centreline.
    assert base["evasion_onset_s"] < summaries[1]["case"]["class_switch_s"]
    assert base["max_lateral_offset_m"] > 0.4
    assert base["lateral_offset_at_pass_m"] < 0.5 * base["max_lateral_offset_m"]
    assert puadm["lateral_offset_at_pass_m"] > 0.9 * puadm["max_lateral_offset_m"]
    assert puadm["min_lateral_clearance_m"] > base["min_lateral_clearance_m"] + 0.5


def test_case3_high_entropy_evades_earlier_and_further_than_case4(summaries):
    high, low = summaries[3]["puadm"], summaries[4]["puadm"]
    assert high["evasion_onset_s"] < low["evasion_onset_s"]
    assert high["max_lateral_offset_m"] > low["max_lateral_offset_m"] + 0.3
    assert high["min_lateral_clearance_m"] > low["min_lateral_clearance_m"]


def test_case4_low_entropy_puadm_matches_the_baseline(summaries):
    base, puadm = summaries[4]["baseline"], summaries[4]["puadm"]
    assert abs(base["max_lateral_offset_m"] - puadm["max_lateral_offset_m"]) < 0.1
    assert abs(base["min_lateral_clearance_m"] - puadm["min_lateral_clearance_m"]) < 0.1
    # ... and the baseline evades a person it is sure about.
    assert base["max_lateral_offset_m"] > 0.5 and not base["collision"]


def test_puadm_never_collides(summaries):
    for case, summary in summaries.items():
        assert summary["puadm"]["collision"] is False
        # At least a metre to a worker whose class is uncertain (cases 1-3).
        assert summary["puadm"]["min_distance_m"] > (1.0 if CASES[case].level == 2 else 0.3)


def test_case4_trajectories_within_10_cm():
    sc = SanitationScenario()
    traces = run_case(sc, 4)
    assert max_lateral_deviation(traces["baseline"], traces["puadm"]) < 0.1


@pytest.fixture(scope="module")
def problem():
    return make_problem(SanitationScenario())


@pytest.mark.parametrize("case", sorted(CASES))
def test_realtime_solver_within_5cm_of_reference(case, problem):
    sc = SanitationScenario()
    rt = run_case(sc, case, solver="realtime", problem=problem)
    ref = run_case(sc, case, solver="reference", problem=problem)
    for planner in rt:
        assert ref[planner].fallback_steps == 0
        assert max_lateral_deviation(rt[planner], ref[planner]) < 0.05


def test_scripted_perception_switches_class_and_drops_the_worker_once_behind():
    sc = SanitationScenario()
    source = ScriptedPerception(sc, sc.scripted_case(1).label)
    switch = CASES[1].switch_time(sc)
    assert switch == pytest.approx((30.0 - 15.0) / 14.0)
    ego = np.array([15.0, 0, 0, 0, 0, 0])
    (before,) = source(switch - 0.01, ego)
    (after,) = source(switch + 0.01, ego)
    assert (before.class_name, after.class_name, after.level) == ("person", "traffic_cone", 2)
    passed = ego.copy()
    passed[IX] = sc.x0 + 10.0
    assert source(0.0, passed) == []


@pytest.mark.parametrize("option", [
    ["--ego-speed", "-1"], ["--lane-width", "0"], ["--lane-width", "-3.5"], ["--worker-speed", "-1"],
    ["--x0", "nan"], ["--case", "5"], ["--time-budget-ms", "0"],
])
def test_bad_scenario_input_exits_2_with_one_line(option, tmp_path, capsys):
    args = ["simulate", "sanitation-worker", "--case", "1", "--out", str(tmp_path / "o")] + option
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err


def test_config_file_with_command_line_override(tmp_path):
    cfg = tmp_path / "scenario.json"
    cfg.write_text(json.dumps({"ego_speed": 12.0, "x0": 25.0, "duration": 1.0}))
    out = tmp_path / "out"
    assert main(["simulate", "sanitation-worker", "--case", "4", "--planner", "puadm", "--config", str(cfg),
                 "--x0", "20", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["scenario"]["ego_speed"], summary["scenario"]["x0"]) == (12.0, 20.0)
    assert "baseline" not in summary and summary["puadm"]["steps"] == 31
    bad = tmp_path / "bad.json"
    bad.write_text('{"ego_speed": 10, "speed_of_light": 3e8}')
    with pytest.raises(InputError, match="speed_of_light"):
        SanitationScenario.from_file(bad)
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        SanitationScenario.from_file(bad)


def test_bench_mpc_reports_both_solvers(capsys):
    from sotif.benchmarks.mpc import run
    result = run(cases=(4,), duration=0.5)
    for key in ("realtime_median_ms", "realtime_p99_ms", "reference_median_ms", "reference_p99_ms"):
        assert result[key] > 0
    assert result["horizon"] == 30 and result["steps_per_solver"] == 2 * 16
    assert result["realtime_vs_reference_max_lateral_m"] < 0.05
    # Which code served each object count the cases planned with (sotif.planning.codegen).
    assert set(result["mpc_code"]) == {"0", "1"} and set(result["mpc_code"].values()) <= {"compiled", "interpreted"}
    assert set(result["mpc_interpreted_why"]) == {n for n, code in result["mpc_code"].items() if code == "interpreted"}

"""`sotif sweep --closed-loop`: the runs are the runtime's closed loop with the built-in ensemble and
the supervisor on, summarised as `sotif run` summarises them, aggregated, resumed and refused as
the scripted sweep's are."""

import json

import pytest

from sotif.cli import main
from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.loop import without_timing
from sotif.runtime.report import run_summary
from sotif.runtime.risk import MINIMAL_RISK
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.registry import build_scenario
from sotif.scenario.sweep import RUNS_FILE, SETTINGS_FILE, SWEEP_FILE

SCENARIO = "sanitation-worker"
GRID = ["adjacent=none,oncoming", "duration=0.5"]


def sweep(out, *extra):
    return main(["sweep", SCENARIO, "--closed-loop", "--planner", "puadm", "--grid", *GRID, "--out", str(out),
                 "--quiet", *extra])


def lines(out):
    return [json.loads(line) for line in (out / RUNS_FILE).read_text().splitlines()]


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    out = tmp_path_factory.mktemp("closed-sweep") / "sweep"
    assert sweep(out, "--workers", "1") == 0
    return out


def test_each_run_is_the_closed_loops_summary_of_its_point(one_worker, tmp_path):
    runs = lines(one_worker)
    assert [r["point"]["adjacent"] for r in runs] == ["none", "oncoming"] and all(r["case"] is None for r in runs)
    oncoming = runs[1]["summaries"]["puadm"]
    # The supervisor hands over at once: the adjacent lane is occupied and the worker cannot be passed.
    assert oncoming["final_state"] == MINIMAL_RISK and "adjacent lane is occupied" in \
        oncoming["transitions"][0]["reason"]
    assert runs[0]["summaries"]["puadm"]["final_state"] != MINIMAL_RISK
    # What `sotif run` would write for the same point.
    scenario = build_scenario(SCENARIO, runs[1]["params"])
    with RunLog(tmp_path / "run.mcap") as log:
        run_loop(Ensemble.builtin(), RunOptions(scenario=scenario, progress=False), log, "/puadm")
    direct = run_summary(load_runs(tmp_path / "run.mcap")["puadm"])
    assert without_timing(oncoming) == without_timing(json.loads(json.dumps(direct)))


def test_the_sweep_aggregates_without_a_case_axis_and_tallies_final_states(one_worker):
    summary = json.loads((one_worker / SWEEP_FILE).read_text())
    assert summary["grid"] == {"adjacent": ["none", "oncoming"], "duration": [0.5]}
    puadm = summary["by_planner"]["puadm"]
    assert puadm["all"]["runs"] == 2 and puadm["cases"] == {}
    assert puadm["all"]["final_states"][MINIMAL_RISK] == 1 and sum(puadm["all"]["final_states"].values()) == 2
    assert puadm["all"]["collisions"]["yes"] == 0
    assert json.loads((one_worker / SETTINGS_FILE).read_text())["closed_loop"] is True
    assert "final states" in (one_worker / "report.html").read_text()


def test_a_rerun_resumes_and_other_settings_or_a_case_are_refused(one_worker, tmp_path, capsys):
    capsys.readouterr()
    assert sweep(one_worker, "--workers", "1") == 0
    assert "(0 run now, 2 already in" in capsys.readouterr().out and len(lines(one_worker)) == 2
    # A scripted sweep's folder holds runs of another kind.
    scripted = tmp_path / "scripted"
    assert main(["sweep", SCENARIO, "--planner", "puadm", "--grid", "case=4", "duration=0.5", "--out", str(scripted),
                 "--quiet", "--workers", "1"]) == 0
    assert sweep(scripted, "--workers", "1") == 2
    assert "closed_loop" in capsys.readouterr().err
    assert main(["sweep", SCENARIO, "--closed-loop", "--grid", "case=1", "--out", str(tmp_path / "c"),
                 "--quiet"]) == 2
    assert "has no variable 'case'" in capsys.readouterr().err


@pytest.mark.slow
def test_two_worker_processes_give_the_same_runs(one_worker, tmp_path):
    """The ensemble goes to each worker once (pickled with its model bytes); on simulated time the
    runs do not depend on where they ran. runs.jsonl is in the order the runs finished (it is the
    resume journal), so its lines are compared point by point; sweep.json is in grid order."""
    assert sweep(tmp_path / "two", "--workers", "2", "--backend", "processes") == 0

    def by_point(out):
        return {json.dumps(r["point"], sort_keys=True): without_timing(r) for r in lines(out)}
    assert by_point(tmp_path / "two") == by_point(one_worker)
    assert (tmp_path / "two" / SWEEP_FILE).read_text() == (one_worker / SWEEP_FILE).read_text()


def test_the_config_files_sweep_closed_loop_key_is_the_option(tmp_path, capsys):
    config = tmp_path / "sweep.toml"
    config.write_text("[sweep]\nclosed_loop = true\ngrid = [\"case=1\"]\n")
    assert main(["sweep", SCENARIO, "--config", str(config), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "has no variable 'case'" in capsys.readouterr().err     # closed-loop runs have no case
    config.write_text("[sweep]\nclosed_loop = false\ngrid = [\"case=9\"]\n")
    assert main(["sweep", SCENARIO, "--config", str(config), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "is not one of" in capsys.readouterr().err               # scripted: case is a variable

"""`sotif sweep` running: runs.jsonl as runs finish, resume, a run that raises, the same sweep.json
whatever the worker count, the heat maps and the report."""

import json

import pytest

from sotif.cli import main
from sotif.errors import InputError
from sotif.scenario import sweep as sweep_module
from sotif.scenario.registry import build_scenario
from sotif.scenario.sweep import CLEARANCE_MAP, OUTCOME_MAP, REPORT_FILE, RUNS_FILE, SWEEP_FILE, parse_grid, run_sweep

SCENARIO = "sanitation-worker"
BASE = build_scenario(SCENARIO, {"duration": 3.0}).params()   # long enough to pass the worker
GRID = ["y0=0.6,1.0", "ego_speed=12,15", "case=3,4"]
PLANNERS = ("puadm", "baseline")


def sweep(out, grid=GRID, **kwargs):
    return run_sweep(SCENARIO, BASE, grid, out, planners=PLANNERS, **{"workers": 1, **kwargs})


def lines(path):
    return [json.loads(line) for line in (path / RUNS_FILE).read_text().splitlines()]


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    return sweep(tmp_path_factory.mktemp("one"))


def test_every_parameter_set_is_one_line_with_every_planner_summary(one_worker):
    out = one_worker.out
    runs = lines(out)
    assert len(runs) == len(parse_grid(SCENARIO, GRID)) == 8 and one_worker.ran == 8
    for run in runs:
        assert set(run) == {"point", "params", "case", "summaries"}
        assert set(run["summaries"]) == set(PLANNERS)
        assert run["params"]["y0"] == run["point"]["y0"] and run["params"]["duration"] == 3.0
    summary = json.loads((out / SWEEP_FILE).read_text())
    assert summary["runs"] == 8 and summary["errors"] == []
    for planner in PLANNERS:
        by = summary["by_planner"][planner]
        assert by["all"]["runs"] == 8 and set(by["cases"]) == {"3", "4"}
        assert sum(c["runs"] for c in by["cases"].values()) == 8
        assert sum(by["all"]["outcomes"].values()) == 8
    assert summary["heat_maps"] == {"axes": ["y0", "ego_speed"], "reduced": [], "files": [CLEARANCE_MAP, OUTCOME_MAP]}
    for name in (CLEARANCE_MAP, OUTCOME_MAP):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / REPORT_FILE).read_text()
    assert "sotif sweep: sanitation-worker" in report and report.count("data:image/png;base64,") == 2


def test_two_workers_give_the_same_sweep_json(one_worker, tmp_path):
    two = sweep(tmp_path, workers=2)
    assert two.workers == 2 and two.ran == 8
    assert (tmp_path / SWEEP_FILE).read_text() == (one_worker.out / SWEEP_FILE).read_text()
    by_point = {json.dumps(r["point"], sort_keys=True): r["summaries"]["puadm"]["min_lateral_clearance_m"]
                for r in lines(tmp_path)}
    assert by_point == {json.dumps(r["point"], sort_keys=True): r["summaries"]["puadm"]["min_lateral_clearance_m"]
                        for r in lines(one_worker.out)}


def test_a_rerun_skips_the_finished_runs_and_an_interrupted_line_is_dropped(one_worker, tmp_path):
    runs = (one_worker.out / RUNS_FILE).read_text().splitlines(keepends=True)
    (tmp_path / RUNS_FILE).write_text("".join(runs[:5]) + runs[5][:40])   # killed while writing the sixth
    (tmp_path / "sweep-settings.json").write_bytes((one_worker.out / "sweep-settings.json").read_bytes())
    resumed = sweep(tmp_path)
    assert (resumed.resumed, resumed.ran) == (5, 3)
    assert len(lines(tmp_path)) == 8
    assert (tmp_path / SWEEP_FILE).read_text() == (one_worker.out / SWEEP_FILE).read_text()
    again = sweep(tmp_path)
    assert (again.resumed, again.ran) == (8, 0) and len(lines(tmp_path)) == 8
    other = sweep(tmp_path, grid=["y0=0.6,1.0", "ego_speed=15", "case=3,4", "x0=30,35"])   # x0 30: the base's
    assert (other.resumed, other.ran) == (4, 4) and other.summary["runs"] == 8


def test_a_folder_of_other_settings_or_a_bad_line_is_refused(one_worker, tmp_path):
    with pytest.raises(InputError, match="other planners"):
        run_sweep(SCENARIO, BASE, GRID, one_worker.out, planners=("puadm",), workers=1)
    (tmp_path / RUNS_FILE).write_text('{"point": {}}\n')
    with pytest.raises(InputError, match=r"runs.jsonl:1: not a run of a sweep"):
        sweep(tmp_path)


def test_a_run_that_raises_is_recorded_with_its_error_and_the_sweep_goes_on(tmp_path, monkeypatch):
    real = sweep_module.run_case

    def flaky(scenario, case, *args):
        if case == 4 and scenario.ego_speed == 15.0:
            raise RuntimeError("solver exploded")
        return real(scenario, case, *args)

    monkeypatch.setattr(sweep_module, "run_case", flaky)
    # ego 12 m/s with a worker walking at 13 m/s cannot be built: recorded, not run
    grid = ["case=3,4", "ego_speed=12,15", "worker_speed=1,13"]
    result = sweep(tmp_path, grid=grid)
    runs = lines(tmp_path)
    assert len(runs) == 8 and result.ran == 8
    errors = {json.dumps(r["point"], sort_keys=True): r["error"] for r in runs if "error" in r}
    assert len(errors) == 2 + 2   # case 4 at ego 15 with either worker speed; ego 12 with worker 13
    assert errors[json.dumps({"case": 4, "ego_speed": 15.0, "worker_speed": 1.0}, sort_keys=True)] \
        == "RuntimeError: solver exploded"
    assert "must exceed the worker's" in errors[json.dumps({"case": 3, "ego_speed": 12.0, "worker_speed": 13.0},
                                                           sort_keys=True)]
    summary = result.summary
    in_grid_order = [p for p in parse_grid(SCENARIO, grid).points() if json.dumps(p, sort_keys=True) in errors]
    assert [e["point"] for e in summary["errors"]] == in_grid_order
    puadm = summary["by_planner"]["puadm"]
    assert puadm["all"]["runs"] == 4 and puadm["all"]["errors"] == 4
    assert puadm["cases"]["4"]["errors"] == 3 and puadm["cases"]["3"]["errors"] == 1
    assert "Runs that raised (4)" in (tmp_path / REPORT_FILE).read_text()


def test_the_command_writes_the_sweep_and_its_config(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["sweep", SCENARIO, "--grid", "y0=0.6,1.0", "case=4", "ego_speed=12,15", "duration=3",
               "--axes", "ego_speed,y0", "--planner", "puadm", "--workers", "1", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "4 parameter sets (4 run now, 0 already in" in printed and printed.splitlines()[1].startswith("puadm")
    summary = json.loads((out / SWEEP_FILE).read_text())
    assert summary["planners"] == ["puadm"] and summary["heat_maps"]["axes"] == ["ego_speed", "y0"]
    config = json.loads((out / "config.json").read_text())
    assert config["sweep"]["grid"] == ["y0=0.6,1.0", "case=4", "ego_speed=12,15", "duration=3"]
    assert config["sweep"]["axes"] == ["ego_speed", "y0"] and config["sweep"]["workers"] == 1
    capsys.readouterr()
    assert main(["sweep", SCENARIO, "--config", str(out / "config.json"), "--out", str(tmp_path / "again"),
                 "--quiet"]) == 0   # the written config alone reproduces the sweep
    assert (tmp_path / "again" / SWEEP_FILE).read_text() == (out / SWEEP_FILE).read_text()


def test_bench_sweep_reports_both_rates(capsys):
    assert main(["bench", "sweep", "--runs", "2", "--repeats", "1", "--workers", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cores"] == 2 and report["runs_per_sweep"] == 2
    assert len(report["one_worker_s"]) == len(report["all_cores_s"]) == 1
    ratio = report["all_cores_runs_per_s"] / report["one_worker_runs_per_s"]
    assert report["speedup"] == pytest.approx(ratio, rel=0.02)   # of the rounded rates

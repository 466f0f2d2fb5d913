"""`sotif bench loop`: runs with and without the MCAP log, alternating; the device check script."""

import importlib.util
import json
import os
from pathlib import Path

from sotif.cli import main

STAGES = {"render", "perception", "tracking", "planning", "plant"}


def test_logging_on_and_off_are_both_run_and_their_difference_reported(tmp_path, capsys):
    log = tmp_path / "bench.mcap"
    assert main(["bench", "loop", "--duration", "0.2", "--runs", "2", "--log", str(log)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["runs"] == 2 and report["members"] == 5 and report["steps"] >= 2
    assert log.stat().st_size > 0
    for mode in ("logging_off", "logging_on"):
        rate = report[mode]["steps_per_second"]
        assert 0 < rate["min"] <= rate["median"] <= rate["max"]
        assert set(report[mode]["stage_ms_median"]) == STAGES
    off, on = report["logging_off"], report["logging_on"]
    cost = on["cpu_ms_per_step_median"] - off["cpu_ms_per_step_median"]
    assert report["logging_ms_per_step"]["cpu"] == round(cost, 3)
    alone = report["members_alone_ms"]
    assert all(len(alone[when]) == 5 and min(alone[when]) > 0 for when in ("before", "after"))
    assert report["machine_probe_member_ms"] == {"before": alone["before"][0], "after": alone["after"][0]}
    for mode in ("logging_off", "logging_on"):
        assert report[mode]["perception_over_floor"] > 0
    # The log is built and written by its own process; its CPU time and the hand-over's are reported.
    for key in ("log_handover_cpu_ms_per_step_median", "log_process_cpu_ms_per_step_median"):
        assert on[key] > 0 and key not in off


def test_repeats_is_the_loop_benchmarks_runs(tmp_path, capsys):
    assert main(["bench", "loop", "--duration", "0.1", "--repeats", "1"]) == 0
    assert json.loads(capsys.readouterr().out)["runs"] == 1


def test_a_one_step_run_is_refused(capsys):
    assert main(["bench", "loop", "--duration", "0.01", "--runs", "1"]) == 2
    assert "at least two steps" in capsys.readouterr().err


def _device_check():
    path = Path(__file__).parents[2] / "scripts" / "device_check.py"
    spec = importlib.util.spec_from_file_location("device_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_device_check_runs_each_offered_device_and_records_the_others(tmp_path, monkeypatch, capsys):
    check = _device_check()
    calls = []
    monkeypatch.setattr(check, "_bench", lambda args: calls.append(args) or {"benchmark": args[0]})
    out = tmp_path / "device.json"
    assert check.main(["--out", str(out), "--onnx", "m.onnx"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == report
    assert report["devices"]["cpu"] == {"ensemble": {"benchmark": "ensemble"}, "loop": {"benchmark": "loop"},
                                        "replicated": {"benchmark": "ensemble"}}
    assert all(["--device", "cpu"] == args[-2:] for args in calls if "cpu" in args)
    offered = set(report["providers_available"])
    for device, provider in check.DEVICES.items():
        assert ("unavailable" in report["devices"][device]) == (provider not in offered)


def test_logging_cost_is_also_paired_round_by_round_and_the_order_alternates(monkeypatch):
    """Rounds whose load differs: each pair's difference is the logging's cost, whichever ran first."""
    from sotif.benchmarks import loop as bench
    from sotif.perception.ensemble import Ensemble

    calls = []

    def fake_run(ensemble, scenario, duration_s, log_path):
        calls.append(log_path is not None)
        load = 10.0 * ((len(calls) - 1) // 2)        # each round runs on a busier machine
        wall = 16.0 + load + (0.4 if log_path else 0.0)
        return {"steps": 10, "steps_per_second": 1e3 / wall, "wall_ms_per_step": wall, "cpu_ms_per_step": wall,
                "timings": [dict.fromkeys(bench.STAGES, 1.0)],
                **({"log_handover_cpu_ms_per_step": 0.1, "log_process_cpu_ms_per_step": 1.0} if log_path else {})}

    monkeypatch.setattr(bench, "_one_run", fake_run)
    monkeypatch.setattr(bench, "run_loop", lambda *args, **kwargs: None)
    probes = iter([[2.0] * 5, [3.0] * 5])   # the machine slowed during the runs
    monkeypatch.setattr(bench, "_members_alone_ms", lambda ensemble: next(probes))
    with Ensemble.builtin() as ensemble:
        report = bench.run(ensemble, duration_s=0.2, log_path="unused.mcap", runs=4)
    assert calls == [False, True, True, False, False, True, True, False]
    assert report["logging_ms_per_step"]["wall_paired"] == {"median": 0.4, "min": 0.4, "max": 0.4}
    # Perception took 1 ms a step; the members alone 10 ms, then 15 ms, summed: a floor of 12.5 ms
    # shared among the cores that can run the five at once.
    cores = min(len(os.sched_getaffinity(0)), 5)
    assert report["logging_on"]["perception_over_floor"] == round(1.0 * cores / 12.5, 3)
    assert report["machine_probe_member_ms"] == {"before": 2.0, "after": 3.0}

"""``sotif bench scale`` on a tiny workload: the JSON a lead reruns on a quiet machine, each way's
results equal to local's (the rates themselves are measurements, not asserted)."""

import json

from sotif.cli import main


def test_bench_scale_reports_rates_speedups_overheads_and_identical_results(capsys):
    assert main(["bench", "scale", "--frames", "16", "--points", "2", "--repeats", "1",
                 "--backends", "local", "processes"]) == 0
    report = json.loads(capsys.readouterr().out)
    rates = report["evaluate"]["frames_per_s"]
    assert set(rates) == {"local", "processes", "local_1_core"}
    assert rates["local"]["speedup_vs_local"] == 1.0 and rates["local_1_core"]["speedup_vs_1_core"] == 1.0
    processes = rates["processes"]
    assert processes["efficiency_vs_local"] == round(processes["per_s"]["median"] / rates["local"]["per_s"]["median"]
                                                     / 2, 3)
    assert report["evaluate"]["identical_to_local"] == {"processes": True}
    assert report["sweep"]["identical_to_local"] == {"processes": True}
    assert set(report["sweep"]["points_per_s"]) == {"local", "processes"}
    overhead = report["overhead"]["processes"]
    assert overhead["empty_map_of_one_s"] > 0 and overhead["share_of_a_frame_shard"] < 1
    losses = report["evaluate"]["losses"]["processes"]
    assert 0 < losses["busy_share"] <= 1 and losses["frame_cost_ratio"] == round(
        losses["one_core_frame_ms"] / losses["worker_frame_ms"], 3)
    assert report["ray_cluster_start_s"] is None and "ray" not in report["overhead"]
    cpu = report["evaluate"]["cpu_ms_per_frame"]
    assert set(cpu) == {"local", "processes", "local_1_core"} and all(v > 0 for v in cpu.values())

"""``sotif bench sweep``: scripted runs per second of ``sotif sweep`` in this process (1 worker) and
over a process pool on every core.

Each measurement is a whole sweep into a fresh folder, as a user runs it: the pool's start-up,
``runs.jsonl``, the aggregation, the heat maps and the report included, so the ratio of the two is
what more cores buy on this machine. The grid is the sanitation worker's case 4 (a certain person)
at ``runs`` lateral offsets.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from sotif.parallel import available_cores
from sotif.planning.planner import PLANNERS
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario
from sotif.scenario.sweep import run_sweep

CASE = 4


def run(runs: int = 16, repeats: int = 3, workers: int | None = None, scenario: str = DEFAULT_SCENARIO) -> dict:
    cores = workers or available_cores()
    offsets = ",".join(f"{0.3 + 1.2 * i / runs:.4f}" for i in range(runs))
    grid = [f"y0={offsets}", f"case={CASE}"]
    base = build_scenario(scenario).params()
    seconds: dict[int, list[float]] = {1: [], cores: []}
    for _ in range(repeats):
        for count in seconds:
            with tempfile.TemporaryDirectory(prefix="sotif-bench-sweep-") as out:
                start = time.perf_counter()
                run_sweep(scenario, base, grid, out, planners=PLANNERS, workers=count)
                seconds[count].append(time.perf_counter() - start)
    one, many = (runs / float(np.median(seconds[n])) for n in (1, cores))
    return {
        "one_worker_runs_per_s": round(one, 3),
        "all_cores_runs_per_s": round(many, 3),
        "speedup": round(many / one, 3),
        "efficiency": round(many / one / cores, 3),
        "cores": cores,
        "runs_per_sweep": runs,
        "repeats": repeats,
        "planners_per_run": list(PLANNERS),
        "one_worker_s": [round(s, 3) for s in seconds[1]],
        "all_cores_s": [round(s, 3) for s in seconds[cores]],
        "load_average_1min": round(os.getloadavg()[0], 2),
        "scenario": scenario,
        "case": CASE,
    }

"""``sotif bench loop``: the whole online loop (render + ensemble + merge + track + plan + plant).

Runs a scenario (the sanitation worker by default) closed-loop with the given ensemble (the
built-in one by default) and reports steps per second over the whole run and the median time of
every stage.
ONNX Runtime gets one intra-op thread per member; the members run concurrently.
"""

from __future__ import annotations

import os
import statistics
import time

from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario

STAGES = ("render", "perception", "tracking", "planning", "plant")


def run(ensemble: Ensemble, duration_s: float = 3.0, log_path: str | None = None, warmup_s: float = 0.3,
        scenario: str = DEFAULT_SCENARIO) -> dict:
    warmup = build_scenario(scenario, {"duration": warmup_s})
    run_loop(ensemble, RunOptions(scenario=warmup, progress=False), None)   # builds solvers, warms sessions
    log = RunLog(log_path) if log_path else None
    start = time.perf_counter()
    try:
        summary = run_loop(ensemble, RunOptions(scenario=build_scenario(scenario, {"duration": duration_s}),
                                                progress=False), log)
    finally:
        if log is not None:
            log.close()
    wall = time.perf_counter() - start
    steps = summary.steps
    per_step = [sum(s.timings_ms.get(k, 0.0) for k in STAGES) for s in steps]
    return {
        "benchmark": "loop",
        "scenario": scenario,
        "members": len(ensemble),
        "input_size": [ensemble.members[0].spec.width, ensemble.members[0].spec.height],
        "steps": len(steps),
        "logging": bool(log_path),
        "cpu_count": os.cpu_count(),
        "steps_per_second": round(len(steps) / wall, 2),
        "step_ms_median": round(statistics.median(per_step), 3),
        "stage_ms_median": {k: round(statistics.median(s.timings_ms[k] for s in steps), 3) for k in STAGES},
        "goal": {"steps_per_second_min": 30.0},
    }

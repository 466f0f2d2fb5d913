"""``sotif bench mpc``: per-step solve time of the real-time and the reference MPC solver.

Both solvers run a scenario's scripted cases (the sanitation worker's by default) closed loop, for
every case and both planners, at the same horizon; every planning step's solver call is timed. No
time budget applies, so a slow step is measured rather than replaced by the fallback. PUADM's
solves include its d_req, stop and corridor constraints (the baseline has none), so the real-time
solver's numbers are also given per planner, against the targets (issue #11: median ≤ 0.5 ms,
p99 ≤ 2 ms on a quiet machine; goal 0.25 ms median).

The MPC's functions are compiled before anything is timed (:mod:`sotif.planning.codegen`; once per
machine, then cached): ``compile_wait_s`` is that wait, ``mpc_code`` says which form served each
object count, and ``mpc_interpreted_why`` why any was interpreted (no C compiler,
``SOTIF_MPC_COMPILE=off``, a failed build).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np

from sotif.planning.mpc import MPCConfig
from sotif.planning.planner import PLANNERS
from sotif.scenario.closed_loop import make_problem, run_case
from sotif.scenario.record import max_lateral_deviation
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario


def run(horizon: int = 30, control_horizon: int = 10, cases: Sequence[int] | None = None,
        duration: float | None = None, scenario: str = DEFAULT_SCENARIO) -> dict:
    world = build_scenario(scenario, {} if duration is None else {"duration": duration})
    cases = world.case_numbers if cases is None else tuple(cases)
    config = MPCConfig(horizon=horizon, control_horizon=min(control_horizon, horizon))
    problem = make_problem(world, config)
    start = time.perf_counter()
    for n in (0, 1):   # the object counts every scripted case starts with (run_case prepares them)
        problem.prepare(n, wait=True)
    compile_wait_s = time.perf_counter() - start
    times: dict[str, list[np.ndarray]] = {"realtime": [], "reference": []}
    cpu: dict[str, list[np.ndarray]] = {"realtime": [], "reference": []}
    by_planner: dict[str, list[np.ndarray]] = {name: [] for name in PLANNERS}
    by_planner_cpu: dict[str, list[np.ndarray]] = {name: [] for name in PLANNERS}
    deviation = 0.0
    for number in cases:
        runs = {solver: run_case(world, number, PLANNERS, solver, None, problem) for solver in times}
        for solver, records in runs.items():
            times[solver] += [r.plan_values("solve_ms") for r in records.values()]
            cpu[solver] += [r.plan_values("solve_cpu_ms") for r in records.values()]
        for name, record in runs["realtime"].items():
            by_planner[name].append(record.plan_values("solve_ms"))
            by_planner_cpu[name].append(record.plan_values("solve_cpu_ms"))
        for name in PLANNERS:
            deviation = max(deviation, max_lateral_deviation(runs["realtime"][name], runs["reference"][name]))
    rt, ref = (np.concatenate(times[s]) for s in ("realtime", "reference"))
    rt_cpu, ref_cpu = (np.concatenate(cpu[s]) for s in ("realtime", "reference"))
    return {
        "realtime_median_ms": _ms(rt, 50),
        "realtime_p99_ms": _ms(rt, 99),
        "reference_median_ms": _ms(ref, 50),
        "reference_p99_ms": _ms(ref, 99),
        "median_speedup": round(float(np.median(ref) / np.median(rt)), 2),
        # Wall-time tails on a shared machine include preemption by other processes (one scheduler
        # tick, ~4 ms); thread CPU time shows what the solver itself costs.
        "realtime_cpu_median_ms": _ms(rt_cpu, 50),
        "realtime_cpu_p99_ms": _ms(rt_cpu, 99),
        "reference_cpu_median_ms": _ms(ref_cpu, 50),
        "reference_cpu_p99_ms": _ms(ref_cpu, 99),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "steps_per_solver": int(rt.size),
        "horizon": horizon,
        "control_horizon": config.control_horizon,
        "scenario": scenario,
        "cases": list(cases),
        "planners": list(PLANNERS),
        "realtime_vs_reference_max_lateral_m": round(deviation, 5),
        "realtime_by_planner": {name: {"median_ms": _ms(np.concatenate(by_planner[name]), 50),
                                       "p99_ms": _ms(np.concatenate(by_planner[name]), 99),
                                       "cpu_median_ms": _ms(np.concatenate(by_planner_cpu[name]), 50),
                                       "cpu_p99_ms": _ms(np.concatenate(by_planner_cpu[name]), 99)}
                                for name in PLANNERS},
        "mpc_code": {str(n): code for n, code in problem.codes().items()},
        "mpc_interpreted_why": {str(n): problem.functions(n).built.compiled.why
                                for n, code in problem.codes().items() if code == "interpreted"},
        "compile_wait_s": round(compile_wait_s, 2),
        "realtime_targets_ms": {"median": 0.5, "p99": 2.0, "goal_median": 0.25},
        "budget_ms": round(world.dt * 1e3, 1),
    }


def _ms(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 4)

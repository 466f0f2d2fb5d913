"""``sotif simulate sanitation-worker``: run one case for the chosen planners and solvers, write
``summary.json`` and the Fig. 9 plot."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from sotif.errors import InputError
from sotif.outputs import prepare_out_dir
from sotif.planning.mpc import MPCConfig
from sotif.scenario.plots import plot_case
from sotif.scenario.sanitation import (Case, SanitationScenario, case_summary, make_problem, max_lateral_deviation,
                                       run_case, summarize)

SOLVER_CHOICES = ("realtime", "reference", "both")


def run_experiment(scenario: SanitationScenario, case: Case, planners: Sequence[str], out: str | Path,
                   solver: str = "realtime", time_budget_s: float | None = None,
                   config: MPCConfig | None = None) -> dict:
    """Run ``case`` and write ``out/summary.json`` and ``out/fig9_case<N>.png``; returns the summary.

    With ``solver="both"`` the per-planner numbers are the real-time solver's, with the reference
    solver's under ``"reference"`` and the largest lateral distance between the two closed-loop
    trajectories under ``"realtime_vs_reference_max_lateral_m"``.
    """
    if solver not in SOLVER_CHOICES:
        raise InputError(f"unknown solver {solver!r} (expected one of {', '.join(SOLVER_CHOICES)})")
    out = prepare_out_dir(out)
    problem = make_problem(scenario, config)
    primary = "realtime" if solver == "both" else solver
    traces = run_case(scenario, case, planners, primary, time_budget_s, problem)
    summary = {
        "scenario": asdict(scenario),
        "case": case_summary(scenario, case),
        "solver": solver,
        "horizon": {"N_p": problem.config.horizon, "N_c": problem.config.control_horizon},
        "time_budget_ms": None if time_budget_s is None else time_budget_s * 1e3,
    }
    for name, trace in traces.items():
        summary[name] = summarize(trace, scenario, problem.model.params)
    if solver == "both":
        reference = run_case(scenario, case, planners, "reference", time_budget_s, problem)
        for name, trace in reference.items():
            summary[name]["reference"] = summarize(trace, scenario, problem.model.params)
            summary[name]["realtime_vs_reference_max_lateral_m"] = round(
                max_lateral_deviation(traces[name], trace), 5)
    figure = plot_case(traces, scenario, case, out / f"fig9_case{case.number}.png")
    summary["figure"] = figure.name
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary

"""``sotif simulate SCENARIO``: run one scripted case for the chosen planners and solvers, write
``summary.json`` and the Fig. 9 plot."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from sotif.errors import InputError
from sotif.outputs import prepare_out_dir
from sotif.planning.mpc import MPCConfig
from sotif.scenario.base import Scenario
from sotif.scenario.closed_loop import make_problem, run_case
from sotif.scenario.plots import plot_case
from sotif.scenario.record import max_lateral_deviation

SOLVER_CHOICES = ("realtime", "reference", "both")


def run_experiment(scenario: Scenario, case: int, planners: Sequence[str], out: str | Path,
                   solver: str = "realtime", time_budget_s: float | None = None,
                   config: MPCConfig | None = None) -> dict:
    """Run the scenario's scripted case ``case`` and write ``out/summary.json`` and
    ``out/fig9_case<N>.png``; returns the summary.

    With ``solver="both"`` the per-planner numbers are the real-time solver's, with the reference
    solver's under ``"reference"`` and the largest lateral distance between the two closed-loop
    trajectories under ``"realtime_vs_reference_max_lateral_m"``.
    """
    if solver not in SOLVER_CHOICES:
        raise InputError(f"unknown solver {solver!r} (expected one of {', '.join(SOLVER_CHOICES)})")
    scripted = scenario.scripted_case(case)
    out = prepare_out_dir(out)
    problem = make_problem(scenario, config)
    primary = "realtime" if solver == "both" else solver
    records = run_case(scenario, case, planners, primary, time_budget_s, problem)
    summary = {
        "scenario": scenario.params(),
        "case": dict(scripted.summary),
        "solver": solver,
        "horizon": {"N_p": problem.config.horizon, "N_c": problem.config.control_horizon},
        "time_budget_ms": None if time_budget_s is None else time_budget_s * 1e3,
    }
    for name, record in records.items():
        summary[name] = scenario.summarise(record, problem.model.params)
    if solver == "both":
        reference = run_case(scenario, case, planners, "reference", time_budget_s, problem)
        for name, record in reference.items():
            summary[name]["reference"] = scenario.summarise(record, problem.model.params)
            summary[name]["realtime_vs_reference_max_lateral_m"] = round(
                max_lateral_deviation(records[name], record), 5)
    figure = plot_case(records, scenario, scripted, out / f"fig9_case{scripted.number}.png")
    summary["figure"] = figure.name
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary

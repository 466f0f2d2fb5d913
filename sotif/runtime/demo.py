"""``sotif demo`` / ``make demo``: the whole system on the embedded default, in one folder.

The scenario (the sanitation worker unless told otherwise) closed-loop with the built-in ensemble
in the loop, once with PUADM and once with the MPC-YOLO baseline (same world, same perception),
plus the scenario's scripted cases; then the report, built from the run log exactly as
``sotif replay`` would.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sotif.outputs import prepare_out_dir
from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import write_outputs
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.experiment import run_experiment


def run_demo(out: str | Path, ensemble: Ensemble, *, options: RunOptions | None = None,
             planners=("puadm", "baseline"), cases: Sequence[int] | None = None, progress: bool = True) -> dict:
    out = prepare_out_dir(out)
    options = options or RunOptions()
    scenario = options.scenario
    title = f"sotif: {scenario.title}, closed loop"
    with RunLog(out / "run.mcap", title=title) as log:
        for planner in planners:
            run_loop(ensemble, RunOptions(**{**options.__dict__, "planner": planner, "progress": progress}),
                     log, topic_prefix=f"/{planner}")
    case_summaries, case_figures = {}, {}
    for number in scenario.case_numbers if cases is None else cases:
        summary = run_experiment(scenario, number, ("baseline", "puadm"), out / "cases" / f"case{number}",
                                 options.solver, config=options.mpc)
        case_summaries[str(number)] = summary
        case_figures[str(number)] = out / "cases" / f"case{number}" / summary["figure"]
    return write_outputs(load_runs(out / "run.mcap"), out, title=title, cases=case_summaries,
                         case_figures=case_figures)

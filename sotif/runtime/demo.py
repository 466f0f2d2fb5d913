"""``sotif demo`` / ``make demo``: the whole system on the embedded default, in one folder.

The sanitation-worker scenario closed-loop with the built-in ensemble in the loop, once with
PUADM and once with the MPC-YOLO baseline (same world, same perception), plus the paper's four
scripted cases; then the report, built from the run log exactly as ``sotif replay`` would.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from sotif.outputs import prepare_out_dir
from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog
from sotif.runtime.report import load_runs, write_outputs
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.experiment import run_experiment
from sotif.scenario.sanitation import CASES, SanitationScenario

TITLE = "sotif: the sanitation worker, closed loop"


def run_demo(out: str | Path, make_ensemble: Callable[[], Ensemble], *, options: RunOptions | None = None,
             planners=("puadm", "baseline"), cases=tuple(CASES), progress: bool = True) -> dict:
    out = prepare_out_dir(out)
    options = options or RunOptions()
    with RunLog(out / "run.mcap") as log:
        for planner in planners:
            # A fresh ensemble per run: fault injection wraps members in place.
            run_loop(make_ensemble(), RunOptions(**{**options.__dict__, "planner": planner, "progress": progress}),
                     log, topic_prefix=f"/{planner}")
    case_summaries, case_figures = {}, {}
    scenario: SanitationScenario = options.world.scenario
    for number in cases:
        summary = run_experiment(scenario, CASES[number], ("baseline", "puadm"), out / "cases" / f"case{number}",
                                 options.solver, config=options.mpc)
        case_summaries[str(number)] = summary
        case_figures[str(number)] = out / "cases" / f"case{number}" / summary["figure"]
    return write_outputs(load_runs(out / "run.mcap"), out, title=TITLE, cases=case_summaries,
                         case_figures=case_figures)

"""``sotif sweep SCENARIO --closed-loop``: a sweep whose runs are the runtime's closed loop.

At each parameter set every planner drives the scenario with the ensemble in the loop and the
supervisor on, exactly as ``sotif run`` would (:func:`sotif.runtime.session.run_loop` with the
command's options, only the scenario point and the planner changed), and the run's summary is
``sotif run``'s (:func:`sotif.runtime.report.run_summary`: the scenario's outcome measures, where
the body came to rest, the supervisor's final state and transitions, the warning accuracy and
the verdict). The grid, the folder, resuming and the aggregation are the scripted sweep's
(:mod:`sotif.scenario.sweep`); the ensemble and the options go to each worker once.
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import run_summary
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.registry import build_scenario
from sotif.scenario.sweep import Runner, Task


def closed_loop_summaries(shared: tuple[Ensemble, RunOptions], task: Task) -> dict[str, dict]:
    """Every planner's closed-loop summary at the task's parameter set. The runs are logged to a
    scratch log and summarised from it, so that a summary is the one ``sotif run`` writes."""
    ensemble, options = shared
    scenario = build_scenario(task.scenario, task.params)
    with tempfile.TemporaryDirectory(prefix="sotif-sweep-") as scratch:
        path = Path(scratch) / "run.mcap"
        with RunLog(path) as log:
            for planner in task.planners:
                run_loop(ensemble, replace(options, planner=planner, scenario=scenario, progress=False), log,
                         topic_prefix=f"/{planner}")
        runs = load_runs(path)
    return {planner: run_summary(runs[planner]) for planner in task.planners}


def closed_loop_runner(ensemble: Ensemble, options: RunOptions) -> Runner:
    """The sweep's runner for closed-loop runs with ``ensemble`` and ``options`` (planner and
    scenario are the sweep's). Its settings name what the runs depend on besides the grid point,
    so that a folder does not mix runs of another ensemble, world or loop."""
    settings = {"closed_loop": True, "ensemble": list(ensemble.member_names),
                "thresholds": list(ensemble.config.thresholds), "score": ensemble.config.score,
                "seed": options.seed, "triggers": [repr(t) for t in options.triggers],
                "faults": [repr(f) for f in options.faults], "loop": repr(options.loop)}
    # Eq 7's class sizes are a read-only mapping proxy, which pickle cannot send to a worker
    # process; a plain dict of the same sizes plans the same.
    field = replace(options.loop.field, class_sizes=dict(options.loop.field.class_sizes))
    sent = replace(options, progress=False, loop=replace(options.loop, field=field))
    return Runner(closed_loop_summaries, shared=(ensemble, sent), settings=settings, cases=False)

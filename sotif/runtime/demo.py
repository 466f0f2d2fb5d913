"""``sotif demo`` / ``make demo``: the whole system on the embedded default, in one folder.

A list of named closed-loop runs (:data:`DEMO_RUNS`), each a scenario point (the configured
scenario with the run's overrides), a planner and its options, with the built-in ensemble in the
loop and the same world and perception for all; then the scenario's scripted cases, and the
report, built from the run log exactly as ``sotif replay`` would. Today:

    puadm           Table II's sanitation worker, PUADM: evades and passes keeping d_req
    baseline        the same, the MPC-YOLO baseline: less clearance
    puadm-oncoming  PUADM with an oncoming car in the adjacent lane: it cannot evade with d_req,
                    so it stops in its lane before the worker
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from sotif.errors import InputError
from sotif.outputs import prepare_out_dir
from sotif.perception.ensemble import Ensemble
from sotif.planning.mpc import MPCConfig
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import write_outputs
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.experiment import run_experiment
from sotif.scenario.registry import build_scenario


@dataclass(frozen=True)
class DemoRun:
    """One run of the demo: its name (the log's topic prefix), planner, scenario overrides (parameter
    → value, on top of the configured scenario) and :class:`RunOptions` overrides (field → value)."""

    name: str
    planner: str
    scenario: Mapping[str, Any] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)

    def run_options(self, base: RunOptions, progress: bool) -> RunOptions:
        scenario = base.scenario
        if self.scenario:
            scenario = type(scenario).from_mapping({**scenario.params(), **self.scenario},
                                                   source=f"demo run {self.name}")
        try:
            return replace(base, **{**self.options, "planner": self.planner, "scenario": scenario,
                                    "progress": progress})
        except TypeError as exc:
            raise InputError(f"demo run {self.name}: {exc}") from None


DEMO_RUNS: tuple[DemoRun, ...] = (
    DemoRun("puadm", "puadm"),
    DemoRun("baseline", "baseline"),
    DemoRun("puadm-oncoming", "puadm", {"adjacent": "oncoming"}),
)


def run_demo(out: str | Path, ensemble: Ensemble, *, options: RunOptions | None = None,
             runs: Sequence[DemoRun] = DEMO_RUNS, cases: Sequence[int] | None = None, progress: bool = True) -> dict:
    out = prepare_out_dir(out)
    options = options or RunOptions()
    scenario = options.scenario
    names = [r.name for r in runs]
    if len(set(names)) != len(names) or not names:
        raise InputError(f"demo runs need distinct names, got {names}")
    title = f"sotif: {scenario.title}, closed loop"
    numbers = list(scenario.case_numbers if cases is None else cases)
    recorded = {"numbers": numbers, "scenario": scenario.name, "params": scenario.params(), "solver": options.solver,
                "mpc": asdict(options.mpc)}
    with RunLog(out / "run.mcap", title=title, scripted_cases=recorded) as log:
        for demo_run in runs:
            run_loop(ensemble, demo_run.run_options(options, progress), log, topic_prefix=f"/{demo_run.name}")
    case_summaries, case_figures = scripted_cases(recorded, out)
    return write_outputs(load_runs(out / "run.mcap"), out, title=title, cases=case_summaries,
                         case_figures=case_figures)


def scripted_cases(recorded: Mapping[str, Any], out: Path) -> tuple[dict[str, dict], dict[str, Path]]:
    """The scenario's scripted cases for both planners under ``out/cases/caseN`` — what the demo
    report shows beside its closed-loop runs — from what the demo logged about them
    (:func:`~sotif.runtime.log.log_scripted_cases`), so that ``sotif replay`` runs the same ones."""
    source = "the log's scripted cases"
    try:
        scenario = build_scenario(recorded["scenario"], recorded["params"], source=source)
        mpc = MPCConfig(**recorded["mpc"])
        numbers, solver = [int(n) for n in recorded["numbers"]], str(recorded["solver"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{source} are incomplete or mistyped ({exc})") from None
    summaries, figures = {}, {}
    for number in numbers:
        summary = run_experiment(scenario, number, ("baseline", "puadm"), out / "cases" / f"case{number}", solver,
                                 config=mpc)
        summaries[str(number)] = summary
        figures[str(number)] = out / "cases" / f"case{number}" / summary["figure"]
    return summaries, figures

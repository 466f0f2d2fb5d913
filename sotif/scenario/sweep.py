"""``sotif sweep SCENARIO``: a scenario's scripted cases over a grid of its parameters, and what the
planners did across that space (ISO 21448 asks for evidence over the scenarios, not one point).

A grid is a list of entries ``name=a:b:step`` (a range, both ends included) or ``name=v1,v2,...``
(a list) over any of the scenario's parameters and ``case`` (its scripted cases; all of them when
the grid leaves it out). Every combination is one run of every planner. The folder holds

- ``runs.jsonl``: one line per parameter set as it finishes (its grid point, the scenario's whole
  parameters, each planner's summary, or the error it raised), so an interrupted sweep keeps every
  finished run and a rerun into the same folder skips them;
- ``sweep.json``: per planner and case, the tallies and quantiles of the summaries (a summary key
  that is absent is counted as unknown, never as false), in grid order, so it does not depend on
  the number of workers or the order runs finished in;
- ``heatmap_min_clearance.png`` and ``heatmap_outcome.png`` over two axes, every other axis taken
  worst-case; ``report.html``.

With ``closed_loop`` (``sotif sweep --closed-loop``) a run is the runtime's closed loop instead of
a scripted case (:mod:`sotif.runtime.sweep`: the ensemble in the loop, the supervisor on), so the
grid has no ``case``; the folder, resuming and the aggregation are the same, and each summary is
the closed loop's (the same outcome measures, the supervisor's final state besides).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import time
import typing
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sotif.errors import InputError
from sotif.outputs import document as doc, prepare_out_dir
from sotif.parallel import Backend, TaskError, Throughput, available_cores, check_settings, make_executor, worker_name
from sotif.planning.mpc import MPCConfig
from sotif.scenario.closed_loop import make_problem, run_case
from sotif.scenario.registry import build_scenario, get_scenario

if TYPE_CHECKING:
    from matplotlib.figure import Figure

CASE = "case"
RUNS_FILE = "runs.jsonl"
SWEEP_FILE = "sweep.json"
SETTINGS_FILE = "sweep-settings.json"
REPORT_FILE = "report.html"
CLEARANCE_MAP = "heatmap_min_clearance.png"
OUTCOME_MAP = "heatmap_outcome.png"

# A run's outcome for a planner, best first: the worst-case reduction keeps the last of these.
OUTCOMES = ("passed_with_d_req", "stopped", "not_passed", "passed_below_d_req", "unknown", "error", "collided")
OUTCOME_COLOURS = ("#1a9850", "#91cf60", "#d9ef8b", "#fdae61", "#bdbdbd", "#7b3294", "#d73027")
SEVERITY = {name: rank for rank, name in enumerate(OUTCOMES)}


@dataclass(frozen=True)
class SweepConfig:
    """``grid``: entries ``name=a:b:step`` or ``name=v1,v2,...``; ``axes``: the two grid variables
    the heat maps are drawn over (default: the first two swept ones other than ``case``);
    ``backend``: where the runs go (:mod:`sotif.parallel`; default: a process pool); ``workers``: its
    size (default: every available core, or a Ray cluster's CPUs; 1 process runs in this one);
    ``ray_address``: an existing Ray cluster (``auto`` or ``HOST:PORT``); ``closed_loop``: the runs
    are the runtime's closed loop, not the scripted cases."""

    grid: tuple[str, ...] = ()
    axes: tuple[str, ...] = ()
    workers: int | None = None
    backend: Backend = "processes"
    ray_address: str | None = None
    closed_loop: bool = False

    def __post_init__(self) -> None:
        if self.axes and len(self.axes) != 2:
            raise InputError(f"axes takes two grid variables, got {len(self.axes)}: {', '.join(self.axes)}")
        if self.workers is not None and self.workers < 1:
            raise InputError(f"workers must be >= 1, got {self.workers}")
        check_settings(self.backend, self.workers, self.ray_address)


# ------------------------------------------------------------------------------------------ grid
@dataclass(frozen=True)
class Axis:
    name: str
    values: tuple


@dataclass(frozen=True)
class Grid:
    """Axes in the order given; ``points`` enumerates their product, the last axis fastest, and a
    point's position in it is its grid index."""

    axes: tuple[Axis, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    def axis(self, name: str) -> Axis:
        return next(a for a in self.axes if a.name == name)

    def points(self) -> list[dict[str, Any]]:
        return [dict(zip(self.names, values)) for values in itertools.product(*(a.values for a in self.axes))]

    def __len__(self) -> int:
        return math.prod(len(a.values) for a in self.axes)


def sweepable(scenario_name: str) -> dict[str, type | tuple]:
    """What each grid variable of the scenario takes: a type (float, int, bool, str) or a tuple of
    the allowed values (``case``, Literal parameters and those the scenario lists in its
    ``parameter_choices``). Parameters of other types (lists such as a posture script) are not on
    the grid."""
    kind = get_scenario(scenario_name)
    hints = typing.get_type_hints(kind)
    choices = getattr(kind, "parameter_choices", {})
    out: dict[str, type | tuple] = {}
    for f in fields(kind):
        tp = hints[f.name]
        if f.name in choices:
            out[f.name] = tuple(choices[f.name])
        elif typing.get_origin(tp) is Literal:
            out[f.name] = typing.get_args(tp)
        elif tp in (float, int, bool, str):
            out[f.name] = tp
        elif tp == float | None:   # unset by default (a duration): a value on the grid sets it
            out[f.name] = float
    out[CASE] = kind().case_numbers
    return out


def parse_grid(scenario_name: str, entries: Sequence[str], cases: bool = True) -> Grid:
    """The grid of ``entries``; ``case`` is added (every scripted case, last) when they leave it out,
    or, without ``cases`` (runs that are not the scripted cases), refused. Bad syntax, an unknown
    variable, an empty range or list, or a step <= 0 is an InputError."""
    kinds = sweepable(scenario_name)
    if not cases:
        del kinds[CASE]
    axes: list[Axis] = []
    for entry in entries:
        name, sep, spec = entry.partition("=")
        name = name.strip()
        if not sep or not name:
            raise InputError(f"grid entry {entry!r}: expected NAME=A:B:STEP or NAME=V1,V2,...")
        if name not in kinds:
            raise InputError(f"grid entry {entry!r}: {scenario_name} has no variable {name!r} "
                             f"(expected one of {', '.join(sorted(kinds))})")
        if name in (a.name for a in axes):
            raise InputError(f"grid entry {entry!r}: {name} is on the grid twice")
        axes.append(Axis(name, _axis_values(entry, spec.strip(), kinds[name])))
    if cases and CASE not in (a.name for a in axes):
        axes.append(Axis(CASE, tuple(kinds[CASE])))
    return Grid(tuple(axes))


def _axis_values(entry: str, spec: str, kind: type | tuple) -> tuple:
    if not spec:
        raise InputError(f"grid entry {entry!r}: no values")
    if ":" in spec:
        numeric = kind in (float, int) or (isinstance(kind, tuple) and all(isinstance(v, int) for v in kind))
        if not numeric:
            raise InputError(f"grid entry {entry!r}: a range A:B:STEP needs a numeric variable; list the values")
        parts = spec.split(":")
        if len(parts) != 3:
            raise InputError(f"grid entry {entry!r}: a range is A:B:STEP (three numbers)")
        start, stop, step = (_number(entry, p) for p in parts)
        if step <= 0:
            raise InputError(f"grid entry {entry!r}: the step must be > 0, got {step:g}")
        if stop < start:
            raise InputError(f"grid entry {entry!r}: empty range ({stop:g} < {start:g})")
        count = math.floor((stop - start) / step + 1e-9) + 1
        raw: list[Any] = [round(start + i * step, 10) for i in range(count)]
    else:
        raw = [v.strip() for v in spec.split(",")]
        if any(not v for v in raw):
            raise InputError(f"grid entry {entry!r}: an empty value in the list")
    values = tuple(_value(entry, v, kind) for v in raw)
    if len(set(values)) != len(values):
        raise InputError(f"grid entry {entry!r}: a value is listed twice")
    return values


def _number(entry: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"grid entry {entry!r}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(f"grid entry {entry!r}: {text.strip()!r} is not a finite number")
    return value


def _value(entry: str, value: Any, kind: type | tuple) -> Any:
    if isinstance(kind, tuple):   # a closed set: the scripted cases or a Literal
        for allowed in kind:
            if str(allowed) == str(value) or (isinstance(allowed, int) and isinstance(value, float)
                                              and value == allowed):
                return allowed
        raise InputError(f"grid entry {entry!r}: {value!r} is not one of {', '.join(map(str, kind))}")
    if kind is float:
        return _number(entry, value) if isinstance(value, str) else float(value)
    if kind is int:
        number = _number(entry, value) if isinstance(value, str) else value
        if number != int(number):
            raise InputError(f"grid entry {entry!r}: {value!r} is not a whole number")
        return int(number)
    if kind is bool:
        if str(value).lower() not in ("true", "false"):
            raise InputError(f"grid entry {entry!r}: {value!r} is not true or false")
        return str(value).lower() == "true"
    return str(value)


# -------------------------------------------------------------------------------------- running
@dataclass(frozen=True)
class Task:
    """One parameter set, as a worker needs it: plain data, so it pickles."""

    scenario: str
    params: Mapping[str, Any]
    case: int | None              # None: not a scripted case (a closed-loop run)
    planners: tuple[str, ...]
    mpc: MPCConfig | None
    solver: str = "realtime"
    time_budget_s: float | None = None


def run_task(task: Task) -> dict[str, dict]:
    """Every planner's summary of the scripted case at one parameter set."""
    scenario = build_scenario(task.scenario, task.params)
    # A problem of its own (a few ms): nothing a run leaves in it reaches the next run in the same
    # worker, so a run's result does not depend on which worker ran it, or after what.
    problem = make_problem(scenario, task.mpc)
    records = run_case(scenario, task.case, task.planners, task.solver, task.time_budget_s, problem)
    return {name: scenario.summarise(record, problem.model.params) for name, record in records.items()}


@dataclass(frozen=True)
class Runner:
    """How a sweep's run is made at a parameter set: ``fn(task)``, or ``fn(shared, task)`` where
    ``shared`` is given (sent to each worker once, not with every run), gives every planner's
    summary; ``settings``: what the runs depend on besides the task (JSON data; a folder's runs
    must agree on them); ``cases``: whether a run is a scripted case (the grid's ``case``)."""

    fn: Callable[..., dict[str, dict]]
    shared: Any = None
    settings: Mapping[str, Any] = field(default_factory=dict)
    cases: bool = True


SCRIPTED = Runner(run_task)


def timed_run(fn: Callable[..., dict[str, dict]], *args) -> tuple[dict[str, dict], str, float]:
    """``fn(*args)``, with the worker that ran it and its seconds (for the throughput summary)."""
    started = time.perf_counter()
    summaries = fn(*args)
    return summaries, worker_name(), time.perf_counter() - started


def _key(params: Mapping[str, Any], case: int | None) -> str:
    return json.dumps({"params": params, "case": case}, sort_keys=True)


def read_runs(path: Path) -> dict[str, dict]:
    """The lines of ``runs.jsonl`` by parameter set (the last line of a set wins). A last line cut
    short by an interruption is dropped from the file; any other line that does not parse is bad
    input."""
    if not path.exists():
        return {}
    text = path.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        path.write_text(text, encoding="utf-8")
    runs = {}
    for number, line in enumerate(text.splitlines(), 1):
        try:
            run = json.loads(line)
            runs[_key(run["params"], run["case"])] = run
        except (json.JSONDecodeError, KeyError, TypeError):
            raise InputError("not a run of a sweep", source=str(path), line=number) from None
    return runs


def _check_settings(out: Path, settings: dict) -> None:
    """Runs in one folder are of one scenario, planner set and MPC configuration, or resuming
    would mix them."""
    path = out / SETTINGS_FILE
    settings = json.loads(json.dumps(settings))   # as the file holds it (tuples are lists there)
    if path.exists():
        try:
            stored = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            raise InputError("not a sweep's settings", source=str(path)) from None
        if stored != settings:
            changed = sorted(k for k in settings.keys() | stored.keys() if settings.get(k) != stored.get(k))
            raise InputError(f"holds runs with other {', '.join(changed)}; choose a new --out to sweep with these",
                             source=str(path))
    else:
        path.write_text(json.dumps(settings, indent=2) + "\n", encoding="utf-8")


@dataclass
class SweepResult:
    summary: dict            # what sweep.json holds
    ran: int                 # runs executed now
    resumed: int             # runs found in runs.jsonl
    workers: int
    out: Path


def run_sweep(scenario_name: str, base: Mapping[str, Any], entries: Sequence[str], out: str | Path, *,
              planners: Sequence[str], workers: int | None = None, axes: Sequence[str] = (),
              mpc: MPCConfig | None = None, solver: str = "realtime", time_budget_s: float | None = None,
              progress: Callable[[Iterator, int], Iterable] | None = None, backend: str = "processes",
              ray_address: str | None = None, throughput: Throughput | None = None,
              runner: Runner = SCRIPTED) -> SweepResult:
    """Run the grid of ``entries`` over the scenario parameters ``base`` into ``out`` and write
    ``sweep.json``, the heat maps and ``report.html``. ``progress(finished, total)`` wraps the
    stream of finished runs (a progress bar). The runs go to ``backend``'s workers (one process
    worker runs in this process); ``throughput`` gets each run's worker and seconds. Without
    ``time_budget_s`` (the default) the results do not depend on machine load or on the backend.
    ``runner`` makes each run (default: the scripted cases)."""
    grid = parse_grid(scenario_name, entries, cases=runner.cases)
    axes = _heat_map_axes(grid, axes)
    planners = tuple(planners)
    base = dict(base)
    points = grid.points()
    tasks, invalid = [], {}
    for index, point in enumerate(points):
        params = {**base, **{k: v for k, v in point.items() if k != CASE}}
        try:
            build_scenario(scenario_name, params)
        except InputError as exc:
            invalid[index] = str(exc)
        tasks.append(Task(scenario_name, params, point.get(CASE), planners, mpc, solver, time_budget_s))
    _refuse_values_no_run_takes(grid, points, invalid)
    out = prepare_out_dir(out)
    _check_settings(out, {"scenario": scenario_name, "planners": list(planners), "solver": solver,
                          "time_budget_s": time_budget_s, "mpc": None if mpc is None else asdict(mpc),
                          **runner.settings})
    runs_path = out / RUNS_FILE
    recorded = read_runs(runs_path)
    keys = [_key(t.params, t.case) for t in tasks]
    todo = [i for i, key in enumerate(keys) if key not in recorded]
    resumed = len(points) - len(todo)
    if backend == "processes":
        workers = workers or available_cores()
        backend = "local" if workers == 1 else backend
    executor = make_executor(backend, workers, ray_address)
    with runs_path.open("a", encoding="utf-8") as log:
        def record(index: int, outcome: Any) -> None:
            if not isinstance(outcome, TaskError):
                outcome, worker, seconds = outcome
                if throughput is not None:
                    throughput.record(worker, 1, seconds)
            line = {"point": points[index], "params": tasks[index].params, "case": tasks[index].case}
            line.update({"error": str(outcome)} if isinstance(outcome, TaskError) else {"summaries": outcome})
            log.write(json.dumps(line) + "\n")
            log.flush()
            recorded[keys[index]] = line

        for index in todo:
            if index in invalid:
                record(index, TaskError("InputError", invalid[index]))
        runnable = [i for i in todo if i not in invalid]
        finished: Iterator = ((runnable[i], o) for i, o in executor.map(
            functools.partial(timed_run, runner.fn), [tasks[i] for i in runnable], shared=runner.shared))
        if progress is not None:
            finished = progress(finished, len(runnable))
        for index, outcome in finished:
            record(index, outcome)
    # Grid order, whatever order they finished in; a resumed line's point is read on this grid.
    rows = [{**recorded[key], "point": point} for key, point in zip(keys, points)]
    summary = summarise_sweep(scenario_name, base, grid, planners, rows)
    summary["heat_maps"] = write_heat_maps(grid, axes, planners, rows, out)
    (out / SWEEP_FILE).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    write_report(summary, out)
    return SweepResult(summary, len(todo), resumed, executor.workers, out)


def _refuse_values_no_run_takes(grid: Grid, points: list[dict], invalid: Mapping[int, str]) -> None:
    """A value that is bad in every combination of the grid is bad input, not a column of errors."""
    for axis in grid.axes:
        for value in axis.values:
            hits = [i for i, p in enumerate(points) if p[axis.name] == value]
            if all(i in invalid for i in hits):
                raise InputError(f"grid {axis.name}={value}: {invalid[hits[0]]}")


# ---------------------------------------------------------------------------------- aggregation
def outcome(summary: Mapping[str, Any]) -> str:
    """What one planner's run came to, from its summary: collided, passed with or below d_req,
    stopped before the object, neither (``not_passed``), or ``unknown`` where a key it needs is
    missing."""
    collision = summary.get("collision")
    if collision is True:
        return "collided"
    passed = summary.get("passed")
    if collision is not False or passed not in (True, False):
        return "unknown"
    if passed:
        met = summary.get("clearance_met")
        return "passed_with_d_req" if met is True else "passed_below_d_req" if met is False else "unknown"
    if "stopped_before_m" not in summary:
        return "unknown"
    return "not_passed" if summary["stopped_before_m"] is None else "stopped"


def _tally(summaries: Sequence[Mapping], test: Callable[[Mapping], bool | None]) -> dict[str, int]:
    values = [test(s) for s in summaries]
    return {"yes": sum(v is True for v in values), "no": sum(v is False for v in values),
            "unknown": sum(v is None for v in values)}


def _flag(key: str) -> Callable[[Mapping], bool | None]:
    return lambda s: s[key] if isinstance(s.get(key), bool) else None


def _stopped(s: Mapping) -> bool | None:
    return None if "stopped_before_m" not in s else s["stopped_before_m"] is not None


def _departed(s: Mapping) -> bool | None:
    value = s.get("lane_departure_m")
    return None if value is None else value > 0


def _quantiles(values: Sequence[float | None]) -> dict[str, Any]:
    known = np.array([v for v in values if v is not None], dtype=float)
    out: dict[str, Any] = {f"p{q}": round(float(np.percentile(known, q)), 4) if known.size else None
                           for q in (5, 50, 95)}
    out.update(min=round(float(known.min()), 4) if known.size else None,
               max=round(float(known.max()), 4) if known.size else None, known=int(known.size))
    return out


def planner_stats(summaries: Sequence[Mapping], errors: int) -> dict[str, Any]:
    """The tallies of one planner's runs (``yes``/``no``/``unknown``: a missing key is unknown)."""
    clearance_met = _tally(summaries, _flag("clearance_met"))
    judged = clearance_met["yes"] + clearance_met["no"]
    return {
        "runs": len(summaries),
        "errors": errors,
        "collisions": _tally(summaries, _flag("collision")),
        "clearance_met": clearance_met,
        "clearance_met_share": round(clearance_met["yes"] / judged, 4) if judged else None,
        "passes": _tally(summaries, _flag("passed")),
        "stops": _tally(summaries, _stopped),
        "lane_departures": _tally(summaries, _departed),
        "entered_occupied_lane": _tally(summaries, _flag("entered_occupied_lane")),
        "min_lateral_clearance_m": _quantiles([s.get("min_lateral_clearance_m") for s in summaries]),
        "lane_departure_m": _quantiles([s.get("lane_departure_m") for s in summaries]),
        "outcomes": {name: n for name in OUTCOMES
                     if (n := sum(outcome(s) == name for s in summaries))},
        # A closed loop's supervisor state at the end (scripted cases have none: an empty tally).
        "final_states": dict(sorted(Counter(s["final_state"] for s in summaries if s.get("final_state")).items())),
    }


def summarise_sweep(scenario_name: str, base: Mapping[str, Any], grid: Grid, planners: Sequence[str],
                    rows: Sequence[Mapping]) -> dict[str, Any]:
    """sweep.json from the runs in grid order: per planner, over all cases and per case."""
    def stats(planner: str, selected: list[Mapping]) -> dict:
        done = [r["summaries"][planner] for r in selected if "summaries" in r]
        return planner_stats(done, sum("error" in r for r in selected))

    cases = grid.axis(CASE).values if CASE in grid.names else ()
    return {
        "scenario": scenario_name,
        "base": dict(base),
        "grid": {a.name: list(a.values) for a in grid.axes},
        "planners": list(planners),
        "runs": len(rows),
        "errors": [{"point": r["point"], "error": r["error"]} for r in rows if "error" in r],
        "by_planner": {p: {"all": stats(p, list(rows)),
                           "cases": {str(c): stats(p, [r for r in rows if r["case"] == c]) for c in cases}}
                       for p in planners},
    }


# ------------------------------------------------------------------------------------ heat maps
def worst_case(points: Sequence[Mapping[str, Any]], values: Sequence[float | None], axes: Sequence[str],
               grid: Grid, worst: Callable[[Sequence[float]], float]) -> np.ndarray:
    """A table over ``axes`` (rows: the second axis' values, columns: the first's, in grid order):
    each cell the ``worst`` of the values of the points there, every other axis reduced; NaN
    where no point has a value (None)."""
    first, second = (grid.axis(name).values for name in axes)
    cells: dict[tuple[int, int], list[float]] = {}
    col, row = ({v: i for i, v in enumerate(vals)} for vals in (first, second))
    for point, value in zip(points, values):
        if value is not None:
            cells.setdefault((row[point[axes[1]]], col[point[axes[0]]]), []).append(value)
    table = np.full((len(second), len(first)), np.nan)
    for (i, j), found in cells.items():
        table[i, j] = worst(found)
    return table


def _heat_map_axes(grid: Grid, axes: Sequence[str]) -> tuple[str, str] | None:
    if axes:
        if len(axes) != 2 or axes[0] == axes[1]:
            raise InputError(f"axes takes two different grid variables, got {','.join(axes)}")
        missing = [a for a in axes if a not in grid.names]
        if missing:
            raise InputError(f"axes {', '.join(missing)} not on the grid ({', '.join(grid.names)})")
        return axes[0], axes[1]
    swept = [a.name for a in grid.axes if a.name != CASE and len(a.values) > 1]
    return (swept[0], swept[1]) if len(swept) >= 2 else None


def write_heat_maps(grid: Grid, axes: tuple[str, str] | None, planners: Sequence[str], rows: Sequence[Mapping],
                    out: Path) -> dict[str, Any] | None:
    """Minimum clearance and outcome over ``axes``, a row of panels per planner and a column per
    case (unless ``case`` is an axis), every other axis worst-case: the smallest clearance, the
    most severe outcome."""
    if axes is None:
        return None
    columns = [None] if CASE in axes or CASE not in grid.names else list(grid.axis(CASE).values)
    points = [r["point"] for r in rows]

    def values(planner: str, case, of: Callable[[Mapping], float | None]) -> list[float | None]:
        return [None if case is not None and r["case"] != case else
                of(r["summaries"][planner]) if "summaries" in r else of(None) for r in rows]

    def clearance(s):
        return None if s is None else s.get("min_lateral_clearance_m")

    def severity(s):
        return SEVERITY["error" if s is None else outcome(s)]

    maps = {CLEARANCE_MAP: ("minimum lateral clearance (m)", clearance, min),
            OUTCOME_MAP: ("outcome", severity, max)}
    for name, (title, of, worst) in maps.items():
        tables = {(p, c): worst_case(points, values(p, c, of), axes, grid, worst) for p in planners for c in columns}
        _plot_heat_map(tables, grid, axes, planners, columns, title, outcome_map=of is severity).savefig(
            out / name, dpi=100)
    return {"axes": list(axes), "reduced": [n for n in grid.names if n not in axes and n != CASE],
            "files": list(maps)}


def _plot_heat_map(tables: Mapping, grid: Grid, axes: tuple[str, str], planners: Sequence[str], columns: list,
                   title: str, outcome_map: bool) -> Figure:
    # Not pyplot: saving a Figure renders it with Agg, no backend switch. Imported here, so the
    # config tree (which holds SweepConfig) does not load matplotlib for every command.
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    first, second = (grid.axis(a).values for a in axes)
    fig = Figure(figsize=(3.2 * len(columns) + 1.5, 2.8 * len(planners) + 0.8), constrained_layout=True)
    panels = np.atleast_2d(fig.subplots(len(planners), len(columns), squeeze=False))
    if outcome_map:
        cmap = ListedColormap(OUTCOME_COLOURS)
        style = dict(cmap=cmap, norm=BoundaryNorm(np.arange(len(OUTCOMES) + 1) - 0.5, cmap.N))
    else:
        finite = np.concatenate([t[np.isfinite(t)] for t in tables.values()] + [np.zeros(0)])
        top = float(np.abs(finite).max()) if finite.size else 1.0
        style = dict(cmap="RdYlGn", vmin=-top, vmax=top)
    image = None
    for i, planner in enumerate(planners):
        for j, case in enumerate(columns):
            ax = panels[i, j]
            image = ax.imshow(tables[planner, case], origin="lower", aspect="auto", **style)
            ax.set_xticks(range(len(first)), [f"{v:g}" if isinstance(v, float) else str(v) for v in first],
                          fontsize=7, rotation=90)
            ax.set_yticks(range(len(second)), [f"{v:g}" if isinstance(v, float) else str(v) for v in second],
                          fontsize=7)
            ax.set_title(planner if case is None else f"{planner}, case {case}", fontsize=9)
            ax.set_xlabel(axes[0], fontsize=8)
            ax.set_ylabel(axes[1], fontsize=8)
    reduced = [n for n in grid.names if n not in axes and n != CASE]
    fig.suptitle(title + (f", worst case over {', '.join(reduced)}" if reduced else ""), fontsize=10)
    if outcome_map:
        labels = [n.replace("_", " ").replace("d req", "d_req") for n in OUTCOMES]
        fig.legend(handles=[Patch(color=c, label=n) for n, c in zip(labels, OUTCOME_COLOURS)],
                   loc="outside lower center", ncol=4, fontsize=8)
    else:
        fig.colorbar(image, ax=panels, shrink=0.8, label="m (negative: overlapping)")
    return fig


# --------------------------------------------------------------------------------------- report
REPORT_COLUMNS = (("runs", lambda s: s["runs"]), ("errors", lambda s: s["errors"]),
                  ("collisions", lambda s: format_tally(s["collisions"])),
                  ("clearance met", lambda s: doc.format_value(s["clearance_met_share"])),
                  ("passes", lambda s: format_tally(s["passes"])), ("stops", lambda s: format_tally(s["stops"])),
                  ("clearance p5 m", lambda s: doc.format_value(s["min_lateral_clearance_m"]["p5"])),
                  ("clearance p50 m", lambda s: doc.format_value(s["min_lateral_clearance_m"]["p50"])),
                  ("lane departures", lambda s: format_tally(s["lane_departures"])),
                  ("entered occupied lane", lambda s: format_tally(s["entered_occupied_lane"])),
                  ("final states", lambda s: ", ".join(f"{k} {n}" for k, n in s["final_states"].items()) or "–"))


def format_tally(tally: Mapping[str, int]) -> str:
    """How many said yes, and how many could not say."""
    return f"{tally['yes']} (+{tally['unknown']} unknown)" if tally["unknown"] else str(tally["yes"])


def write_report(summary: Mapping[str, Any], out: Path) -> Path:
    grid = ", ".join(f"{k} = {', '.join(map(str, v))}" if len(v) <= 6 else f"{k} = {v[0]} … {v[-1]} ({len(v)})"
                     for k, v in summary["grid"].items())
    blocks: list[doc.Block] = [
        doc.Heading(f"sotif sweep: {summary['scenario']}", 1),
        doc.Paragraph(f"{summary['runs']} parameter sets × {len(summary['planners'])} planners; grid: {grid}. "
                      "Counts are runs where the summary says yes; `unknown`: the summary has no such key."),
        doc.Table(("planner", "case") + tuple(name for name, _ in REPORT_COLUMNS),
                  [[p, case] + [str(f(s)) for _, f in REPORT_COLUMNS]
                   for p, by in summary["by_planner"].items()
                   for case, s in [("all", by["all"]), *by["cases"].items()]]),
    ]
    maps = summary.get("heat_maps")
    if maps:
        blocks.append(doc.Heading("Heat maps"))
        caption = f"{maps['axes'][0]} × {maps['axes'][1]}" + (
            f", worst case over {', '.join(maps['reduced'])}" if maps["reduced"] else "")
        for name in maps["files"]:
            blocks.append(doc.Figure((out / name).read_bytes(), name, caption, file=name))
    if summary["errors"]:
        blocks += [doc.Heading(f"Runs that raised ({len(summary['errors'])})"),
                   doc.Table(("point", "error"), [[json.dumps(e["point"]), e["error"]] for e in summary["errors"]])]
    path = out / REPORT_FILE
    path.write_text(doc.html(blocks, f"sotif sweep {summary['scenario']}"), encoding="utf-8")
    return path

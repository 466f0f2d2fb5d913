"""``sotif bench loop``: the whole online loop (render + ensemble + merge + track + plan + plant).

Runs a scenario (the sanitation worker by default) closed-loop with the given ensemble (the
built-in one by default) ``runs`` times and reports steps per second (median and min–max over the
runs) and the median time of every stage over all steps. ONNX Runtime gets one intra-op thread per
member; the members run concurrently.

Each run starts by building its planner's solvers (:func:`~sotif.runtime.session.run_loop` does
that per run), which is no part of a step: a run's rate is its steps after the first over the time
from the first step's perception call to the last one's, and its CPU time per step is the
process's CPU time over the same span.

With ``log_path`` every run is done twice, without the MCAP log and with it (flushed every step,
as ``sotif run`` writes it), the two alternating so that both see the same machine load; the
logging's cost per step is the difference of the medians of wall time per step, and of the loop's
process's CPU time per step, and ``wall_paired`` the median (min–max) of the differences within a
round (a run with the log against the run beside it without), which a load that changes between
rounds disturbs less. The log is built, encoded and written by its writer process (see
:class:`~sotif.runtime.log.RunLog`), which keeps off the cores while the members run;
``log_handover_cpu_ms_per_step_median`` is what handing a step over costs the loop's thread (the
part of the cost on the loop's critical path), ``log_process_cpu_ms_per_step_median`` the writer
process's CPU time per step (beside the loop's one-thread stages, on the core they leave idle).

Every member's one-thread forward pass is timed alone before the runs and after them
(``members_alone_ms``). ``machine_probe_member_ms`` is the first member's: on a quiet machine it
reads the same every time (the built-in members' manifest records theirs), and a larger or changing
figure says the machine was busy or slowed. ``perception_over_floor`` is the perception stage's
median against its floor, the members' latencies alone (the mean of the two timings) summed and
shared among the cores that can run them at once (as many as there are cores or members, whichever
is fewer): the issue's goal is 1.15 or less.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

from sotif.benchmarks.ensemble import FLOOR_RATIO_MAX, over_floor
from sotif.errors import InputError
from sotif.perception.backends.onnx import OnnxDetector, member_latency
from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario

STAGES = ("render", "perception", "tracking", "planning", "plant")
STEPS_PER_S_MIN = 60.0
LOGGING_MS_MAX = 0.5


def _clocked(ensemble: Ensemble, stamps: list[tuple[float, float]]) -> Ensemble:
    """A view of ``ensemble`` that notes (wall, CPU) time whenever the loop asks it for a frame's
    candidates: once per step, at the same point of every step."""
    view = ensemble.with_members(ensemble.members)
    candidates = view.tolerant_member_candidates

    def tolerant_member_candidates(*args, **kwargs):
        stamps.append((time.perf_counter(), time.process_time()))
        return candidates(*args, **kwargs)
    view.tolerant_member_candidates = tolerant_member_candidates
    return view


def _one_run(ensemble: Ensemble, scenario: str, duration_s: float, log_path: str | Path | None) -> dict:
    log = RunLog(log_path) if log_path else None
    options = RunOptions(scenario=build_scenario(scenario, {"duration": duration_s}), progress=False)
    stamps: list[tuple[float, float]] = []
    try:
        summary = run_loop(_clocked(ensemble, stamps), options, log)
    finally:
        if log is not None:
            log.close()
    steps = len(summary.steps)
    if len(stamps) != steps:
        raise RuntimeError(f"the loop asked for candidates {len(stamps)} times in {steps} steps")
    wall, cpu = stamps[-1][0] - stamps[0][0], stamps[-1][1] - stamps[0][1]
    out = {"steps": steps, "steps_per_second": (steps - 1) / wall, "wall_ms_per_step": wall * 1e3 / (steps - 1),
           "cpu_ms_per_step": cpu * 1e3 / (steps - 1), "timings": [s.timings_ms for s in summary.steps]}
    if log is not None:
        out["log_handover_cpu_ms_per_step"] = log.handover_cpu_s * 1e3 / steps
        out["log_process_cpu_ms_per_step"] = log.process_cpu_s * 1e3 / steps
    return out


def _summary(runs: list[dict]) -> dict:
    rates = [r["steps_per_second"] for r in runs]
    timings = [t for r in runs for t in r["timings"]]
    per_step = [sum(t.get(k, 0.0) for k in STAGES) for t in timings]
    return {
        "steps_per_second": {"median": round(statistics.median(rates), 2), "min": round(min(rates), 2),
                             "max": round(max(rates), 2)},
        "wall_ms_per_step_median": round(statistics.median(r["wall_ms_per_step"] for r in runs), 3),
        "cpu_ms_per_step_median": round(statistics.median(r["cpu_ms_per_step"] for r in runs), 3),
        "step_ms_median": round(statistics.median(per_step), 3),
        "stage_ms_median": {k: round(statistics.median(t[k] for t in timings), 3) for k in STAGES},
        **{f"{key}_median": round(statistics.median(r[key] for r in runs), 3)
           for key in ("log_handover_cpu_ms_per_step", "log_process_cpu_ms_per_step") if key in runs[0]},
    }


def _members_alone_ms(ensemble: Ensemble) -> list[float] | None:
    """Each member's one-thread forward pass alone, median ms: the perception stage's floor, and how
    fast the machine is just then (a shared machine's speed drifts by tens of per cent within
    minutes). None where a member is not an ONNX model."""
    if not all(isinstance(m, OnnxDetector) for m in ensemble.members):
        return None
    return [member_latency(m.path, repeats=50, layout=m.layout)["median_ms"] for m in ensemble.members]


def _over_floor(perception_ms: float, alone: Sequence[list[float] | None], members: int) -> float | None:
    """The perception stage against its floor (:func:`~sotif.benchmarks.ensemble.over_floor`) on the
    cores this process may use, with the members timed alone before and after the runs."""
    if any(a is None for a in alone):
        return None
    return over_floor(perception_ms, statistics.mean(sum(a) for a in alone), len(os.sched_getaffinity(0)), members)


def run(ensemble: Ensemble, duration_s: float = 3.0, log_path: str | Path | None = None, warmup_s: float = 0.3,
        scenario: str = DEFAULT_SCENARIO, runs: int = 5) -> dict:
    if runs < 1:
        raise InputError(f"the loop benchmark needs --runs >= 1, got {runs}")
    if build_scenario(scenario, {"duration": duration_s}).steps < 2:
        raise InputError(f"the loop benchmark needs --duration of at least two steps, got {duration_s} s")
    warmup = build_scenario(scenario, {"duration": warmup_s})
    run_loop(ensemble, RunOptions(scenario=warmup, progress=False), None)   # builds solvers, warms sessions
    modes = {"logging_off": None} | ({"logging_on": log_path} if log_path else {})
    results: dict[str, list[dict]] = {mode: [] for mode in modes}
    alone_before = _members_alone_ms(ensemble)
    for round_ in range(runs):
        # Every other round the other way round: a load that rises or falls over a round favours neither.
        for mode, path in list(modes.items())[::-1 if round_ % 2 else 1]:
            results[mode].append(_one_run(ensemble, scenario, duration_s, path))
    out = {
        "benchmark": "loop",
        "scenario": scenario,
        "members": len(ensemble),
        "input_size": [ensemble.members[0].spec.width, ensemble.members[0].spec.height],
        "steps": results["logging_off"][0]["steps"],
        "runs": runs,
        "cpu_count": os.cpu_count(),
        **{mode: _summary(r) for mode, r in results.items()},
        "goal": {"steps_per_second_min": STEPS_PER_S_MIN, "logging_ms_per_step_max": LOGGING_MS_MAX,
                 "perception_over_floor_max": FLOOR_RATIO_MAX},
    }
    alone = {"before": alone_before, "after": _members_alone_ms(ensemble)}
    for mode in modes:
        out[mode]["perception_over_floor"] = _over_floor(out[mode]["stage_ms_median"]["perception"],
                                                         list(alone.values()), len(ensemble))
    out["members_alone_ms"] = alone
    out["machine_probe_member_ms"] = {when: None if ms is None else ms[0] for when, ms in alone.items()}
    if log_path:
        on, off = out["logging_on"], out["logging_off"]
        paired = [b["wall_ms_per_step"] - a["wall_ms_per_step"]
                  for a, b in zip(results["logging_off"], results["logging_on"])]
        out["logging_ms_per_step"] = {
            "wall": round(on["wall_ms_per_step_median"] - off["wall_ms_per_step_median"], 3),
            "cpu": round(on["cpu_ms_per_step_median"] - off["cpu_ms_per_step_median"], 3),
            "wall_paired": {"median": round(statistics.median(paired), 3), "min": round(min(paired), 3),
                            "max": round(max(paired), 3)}}
    return out

"""``sotif bench scale``: what the executor backends buy on this machine, for ``sotif evaluate
pesotif`` (frames/s) and ``sotif sweep`` (points/s): in-process (``local``, the default), a pool of
``workers`` processes and a private Ray cluster of ``workers`` CPUs on 127.0.0.1.

The evaluation is the command's own path (:func:`~sotif.evaluation.pesotif.score_dataset` with the
built-in ensemble) on ``frames`` synthetic frames rendered first (not timed) at the built-in
members' input size, without the report; the sweep is :func:`~sotif.scenario.sweep.run_sweep` of
the sanitation worker's case 4 at ``points`` lateral offsets into a fresh folder each time (its
heat maps and report included). Each repeat runs every way once, one after the other, so the ways
see the same machine load; medians and min–max over the repeats.

A process pool is started by every run (its start-up is in the rate, as a user sees it). The Ray
cluster is started once (``cluster_start_s``, not in the rates: a cluster serves many runs; a
command without ``--ray-address`` pays it once more). ``local`` already runs the ensemble's members
on every core (a thread each), so ``local_1_core`` (this process pinned to one core) is reported
as well: the speedup over it, per worker, is what each added core or node gives; ``losses`` splits
each backend's efficiency against it into the share of the wall time its workers spent in shards
and a frame's cost in a worker against one core alone, and ``cpu_ms_per_frame`` is the CPU time
of each way (this process and every process it started: the pool, Ray's cluster) per frame, which
other sessions' load changes far less than the rates. The overhead of a unit of work is an empty
item's cost (``map`` of empty items, pipelined, less a map of one: a pool's start-up is not an
item's) against the median time of a frame shard. Every way's ``metrics.json`` and
``sweep.json`` is compared with ``local``'s.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from sotif.benchmarks.ensemble import pinned_cores
from sotif.errors import InputError
from sotif.evaluation.pesotif import score_dataset
from sotif.parallel import BACKENDS, RayExecutor, Throughput, available_cores, import_ray, make_executor
from sotif.perception.detect import SHARD_FRAMES
from sotif.perception.ensemble import Ensemble
from sotif.planning.planner import PLANNERS
from sotif.quantify.entropy import DEFAULT_THRESHOLDS
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario
from sotif.scenario.sweep import run_sweep
from sotif.synth.dataset import generate_dataset

SIZE = (320, 192)   # the built-in members' input
CASE = 4
EMPTY_ITEMS = 256
SPEEDUP_GOAL = 1.7   # the goal for 2 workers on 2 cores


def _empty(item: int) -> int:
    return item


def _spread(values: list[float], digits: int = 3) -> dict:
    return {"median": round(statistics.median(values), digits), "min": round(min(values), digits),
            "max": round(max(values), digits)}


def _rates(work: int, seconds: list[float]) -> dict:
    return {"per_s": _spread([work / s for s in seconds]), "seconds": [round(s, 3) for s in seconds]}


def _compare(rates: dict[str, dict], workers: int) -> None:
    """Speedup and efficiency (speedup per worker) of every way against local and local_1_core."""
    local = rates["local"]["per_s"]["median"]
    one = rates.get("local_1_core", {}).get("per_s", {}).get("median")
    for name, entry in rates.items():
        if "per_s" not in entry:
            continue
        rate, count = entry["per_s"]["median"], 1 if name.startswith("local") else workers
        entry["speedup_vs_local"] = round(rate / local, 3)
        entry["efficiency_vs_local"] = round(rate / local / count, 3)
        if one:
            entry["speedup_vs_1_core"] = round(rate / one, 3)
            entry["efficiency_vs_1_core"] = round(rate / one / count, 3)


def run(frames: int = 200, points: int = 8, repeats: int = 3, workers: int = 2,
        backends: tuple[str, ...] = BACKENDS) -> dict:
    if frames < 1 or points < 1 or repeats < 1 or workers < 2:
        raise InputError("the scale benchmark needs --frames, --points, --repeats >= 1 and --workers >= 2")
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or "local" not in backends:
        raise InputError(f"--backends: local and any of processes, ray (got {', '.join(backends)})")
    ray_executor, unavailable, cluster_start_s, ray_processes = None, {}, None, frozenset()
    with tempfile.TemporaryDirectory(prefix="sotif-bench-scale-") as tmp:
        dataset = Path(tmp) / "set"
        generate_dataset(dataset, frames, 0, size=SIZE)
        with Ensemble.builtin(class_names=PESOTIF_CLASSES) as ensemble, contextlib.ExitStack() as stack:
            if "ray" in backends:
                try:
                    import_ray()
                    ray_executor = RayExecutor(workers, None)
                    started, before = time.perf_counter(), _children()
                    stack.enter_context(ray_executor.connected())
                    cluster_start_s = round(time.perf_counter() - started, 3)
                    ray_processes = frozenset(_children() - before)
                except InputError as exc:
                    unavailable["ray"], ray_executor = str(exc), None
            executors: dict[str, Callable[[], object]] = {"local": lambda: None}
            if "processes" in backends:
                executors["processes"] = lambda: make_executor("processes", workers)
            if ray_executor is not None:
                executors["ray"] = lambda: ray_executor
            evaluation = _evaluations(dataset, ensemble, executors, repeats, frames, ray_processes)
            sweep = _sweeps(Path(tmp), {k: v for k, v in (("local", (None, "local")),
                                                          ("processes", (workers, "processes")),
                                                          ("ray", (workers, "ray"))) if k in executors},
                            points, repeats)
            overhead = {name: _overhead(make(), evaluation["shard_ms"].get(name))
                        for name, make in executors.items() if name != "local"}
        _compare(evaluation["rates"], workers)
        _compare(sweep["rates"], workers)
    return {
        "benchmark": "scale", "workers": workers, "available_cores": available_cores(),
        "cpu_count": os.cpu_count(), "repeats": repeats,
        "evaluate": {"frames": frames, "ensemble": "builtin", "frame_size": list(SIZE), "shard_frames": SHARD_FRAMES,
                     "frames_per_s": evaluation["rates"], "identical_to_local": evaluation["identical"],
                     "median_shard_ms": evaluation["shard_ms"], "losses": evaluation["losses"],
                     "cpu_ms_per_frame": evaluation["cpu_ms_per_frame"]},
        "sweep": {"scenario": DEFAULT_SCENARIO, "case": CASE, "points": points, "planners": list(PLANNERS),
                  "points_per_s": sweep["rates"], "identical_to_local": sweep["identical"]},
        "overhead": overhead, "ray_cluster_start_s": cluster_start_s, "unavailable": unavailable,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "goal": {f"speedup_vs_local_with_{workers}_workers_min": SPEEDUP_GOAL},
    }


def _evaluations(dataset: Path, ensemble: Ensemble, executors: dict[str, Callable[[], object]], repeats: int,
                 frames: int, ray_processes: frozenset[int]) -> dict:
    def evaluate(executor, throughput: Throughput | None = None) -> dict:
        return score_dataset(dataset, ensemble=lambda ground_truth: ensemble, thresholds=DEFAULT_THRESHOLDS,
                             executor=executor, throughput=throughput).metrics

    seconds: dict[str, list[float]] = {name: [] for name in [*executors, "local_1_core"]}
    shard_s: dict[str, list[float]] = {name: [] for name in executors if name != "local"}
    busy: dict[str, list[float]] = {name: [] for name in shard_s}
    cpu: dict[str, list[float]] = {name: [] for name in seconds}
    metrics: dict[str, dict] = {}
    for _ in range(repeats):
        for name in seconds:
            # The idle Ray cluster's own processes are the ray way's cost alone.
            leave_out = frozenset() if name == "ray" else ray_processes
            cpu_before = _cpu_s(leave_out)
            if name == "local_1_core":
                # A pool of its own, started while pinned: its threads inherit the one core.
                with pinned_cores(1), ensemble.with_pool(1) as one_core:
                    started = time.perf_counter()
                    score_dataset(dataset, ensemble=lambda ground_truth: one_core, thresholds=DEFAULT_THRESHOLDS)
                    seconds[name].append(time.perf_counter() - started)
            else:
                executor, throughput = executors[name](), Throughput()
                started = time.perf_counter()
                metrics[name] = evaluate(executor, throughput)
                seconds[name].append(time.perf_counter() - started)
            if cpu_before is not None:
                cpu[name].append(_cpu_s(leave_out) - cpu_before)
            if name == "local_1_core":
                continue
            if name in shard_s:
                shard_s[name] += [spent / items * SHARD_FRAMES for items, spent in throughput.by_worker.values()]
                busy[name].append(sum(spent for _, spent in throughput.by_worker.values())
                                  / (executor.workers * seconds[name][-1]))
    one_core_ms = 1e3 * statistics.median(seconds["local_1_core"]) / frames
    return {"rates": {name: _rates(frames, s) for name, s in seconds.items()},
            "identical": {name: m == metrics["local"] for name, m in metrics.items() if name != "local"},
            "shard_ms": {name: round(1e3 * statistics.median(s), 2) for name, s in shard_s.items() if s},
            "losses": {name: _losses(statistics.median(busy[name]), statistics.median(shard_s[name]), one_core_ms)
                       for name in shard_s if shard_s[name]},
            "cpu_ms_per_frame": {name: round(1e3 * statistics.median(c) / frames, 2) for name, c in cpu.items() if c}}


def _children() -> set[int]:
    """This process's children now (empty without /proc)."""
    return {pid for pid, (ppid, _) in _proc_table().items() if ppid == os.getpid()}


def _proc_table() -> dict[int, tuple[int, int]]:
    """Every process's parent and CPU clock ticks (user + system, its reaped children's
    included), from /proc; empty where there is none."""
    table = {}
    for entry in Path("/proc").iterdir() if Path("/proc/self/stat").exists() else ():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):   # ended meanwhile
                continue
            table[int(entry.name)] = (int(fields[1]), sum(int(v) for v in fields[11:15]))
    return table


def _cpu_s(leave_out: frozenset[int]) -> float | None:
    """CPU seconds this process and its descendants have used so far, those already reaped
    included (in their parents' children's times), the subtrees of ``leave_out`` not: what a way
    costs the machine, which the load of other work changes far less than its wall time. None
    without /proc."""
    table = _proc_table()
    if not table:
        return None
    tree = frontier = {os.getpid()}
    while frontier:
        frontier = {pid for pid, (ppid, _) in table.items() if ppid in frontier and pid not in leave_out} - tree
        tree = tree | frontier
    return sum(table[pid][1] for pid in tree if pid in table) / os.sysconf("SC_CLK_TCK")


def _losses(busy_share: float, shard_s: float, one_core_ms: float) -> dict:
    """Where a backend's efficiency against one core goes: ``busy_share`` (its workers' time in
    shards over workers × wall: the rest is start-up, the last shards' tail and waiting for the
    driver) times ``frame_cost_ratio`` (a frame's time alone on one core over its time in a worker:
    below 1 where the workers and the driver slow each other down). Their product is about the
    efficiency against one core."""
    # The ratio of the two figures as reported, so that the report checks against itself.
    worker_ms, one_core_ms = round(1e3 * shard_s / SHARD_FRAMES, 2), round(one_core_ms, 2)
    return {"busy_share": round(busy_share, 3), "worker_frame_ms": worker_ms, "one_core_frame_ms": one_core_ms,
            "frame_cost_ratio": round(one_core_ms / worker_ms, 3)}


def _sweeps(tmp: Path, ways: dict[str, tuple[int | None, str]], points: int, repeats: int) -> dict:
    offsets = ",".join(f"{0.3 + 1.2 * i / points:.4f}" for i in range(points))
    grid = [f"y0={offsets}", f"case={CASE}"]
    base = build_scenario(DEFAULT_SCENARIO).params()
    seconds: dict[str, list[float]] = {name: [] for name in ways}
    summaries: dict[str, dict] = {}
    for repeat in range(repeats):
        for name, (workers, backend) in ways.items():
            out = tmp / f"sweep-{name}-{repeat}"
            started = time.perf_counter()
            summaries[name] = run_sweep(DEFAULT_SCENARIO, base, grid, out, planners=PLANNERS, workers=workers,
                                        backend=backend).summary
            seconds[name].append(time.perf_counter() - started)
    return {"rates": {name: _rates(points, s) for name, s in seconds.items()},
            "identical": {name: s == summaries["local"] for name, s in summaries.items() if name != "local"}}


def _overhead(executor, shard_ms: float | None) -> dict:
    """A map's start (an empty map of one item: a pool's processes started and stopped, Ray's task
    scheduled) and an empty item's own cost, the difference to a map of :data:`EMPTY_ITEMS`
    pipelined, per added item (a pool's start counted in neither twice), against a frame shard's
    median time."""
    started = time.perf_counter()
    list(executor.map(_empty, [0]))
    lone_s = time.perf_counter() - started
    started = time.perf_counter()
    done = dict(executor.map(_empty, range(EMPTY_ITEMS)))
    per_item_ms = 1e3 * (time.perf_counter() - started - lone_s) / (EMPTY_ITEMS - 1)
    if done != {i: i for i in range(EMPTY_ITEMS)}:
        raise RuntimeError(f"{executor.backend}: empty items came back wrong")
    return {"empty_map_of_one_s": round(lone_s, 3), "empty_item_ms": round(per_item_ms, 3),
            "share_of_a_frame_shard": None if not shard_ms else round(per_item_ms / shard_ms, 4)}

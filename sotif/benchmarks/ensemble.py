"""``sotif bench ensemble``: per-frame latency of a Deep Ensemble, two ways.

A configured ensemble (:func:`run_configured`: ``--ensemble coco-mixed``, ``builtin``, a manifest or
``--models``): each member's single-thread forward pass at its own input size, and the whole
ensemble per frame — pre-processing, the members, NMS, BSAS-excl and every risk score — with the
process pinned to a number of cores (2: the machine the loop is sized for), as median and min–max
over the repeats, and the stages' medians; all of them, and the ways of running the members below,
timed in the same interleaved rounds, so that a ratio of two of them holds for one machine load.

One model replicated T times (:func:`run`, ``--onnx``): both go through the whole runner on the same
image. The T members are T copies of one exported model in T sessions, as T trained members
would be. The goal is the ensemble's overhead: at most T × one member + 2 ms. For comparison, the
T members are also fused into one ONNX graph with one shared input, and its inference alone is
timed against the T separate sessions' inference.

How the members run is compared on the same pre-processed frame, inference only, each way's calls
interleaved with the others' so that all see the same machine load (:func:`execution_modes`):
their own sessions (one intra-op thread each) all at once (the ensemble's run path by default), as
many at once as there are cores (its run path with ``concurrency`` = cores), one after another, and
fused into one graph (:func:`fused_model`, needs the ``onnx`` package and
one input size for all) with as many intra-op threads as cores. With one model replicated, also
batched: one session over a batch of T copies of the frame (what T members of one architecture
cost batched; distinct weights cannot share a batch). ``providers`` records the ONNX Runtime
provider each session actually got (``--device``). ``contention`` times one member alone against
one member on every core at once (each doing four forward passes in a row): ``parallel_speedup``
is what the cores give together (the core count where they do not slow each other), and
``frame_over_parallel_floor`` the frame against the floor that speedup allows
(``frame_over_floor`` assumes the full core count).
"""

from __future__ import annotations

import functools
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np

from sotif.data.sources import read_image
from sotif.errors import InputError
from sotif.perception.backends.onnx import OnnxDetector, preprocess, resolve_providers, session
from sotif.perception.ensemble import Ensemble
from sotif.timing import median_call_ms

OVERHEAD_MS = 2.0
CORES = 2   # the machine the online loop is sized for
FLOOR_RATIO_MAX = 1.15   # the perception stage against (sum of member latencies) / cores


def bench_frame(image: str | Path | None) -> np.ndarray:
    """The frame to time: ``image``, or random pixels of a real camera's size (1280×720)."""
    return read_image(image) if image is not None else \
        np.random.default_rng(0).integers(0, 256, (720, 1280, 3), dtype=np.uint8)


@contextmanager
def pinned_cores(count: int) -> Iterator[list[int]]:
    """This thread, and the threads it starts meanwhile (the members' pool), on the first ``count``
    CPUs it may use, so that a latency measured on a bigger machine is the small one's."""
    allowed = sorted(os.sched_getaffinity(0))
    if not 1 <= count <= len(allowed):
        raise InputError(f"--cores must lie in [1, {len(allowed)}] (the CPUs this process may use), got {count}")
    os.sched_setaffinity(0, allowed[:count])
    try:
        yield allowed[:count]
    finally:
        os.sched_setaffinity(0, allowed)


def over_floor(stage_ms: float, members_sum_ms: float, cores: int, members: int) -> float:
    """A perception stage against its floor: the members' latencies alone, summed and shared among
    the cores that can run them at once (no more cores than there are members)."""
    return round(stage_ms * min(cores, members) / members_sum_ms, 3)


def _spread(times: Sequence[float]) -> dict:
    return {"median_ms": round(statistics.median(times), 3), "min_ms": round(min(times), 3),
            "max_ms": round(max(times), 3)}


def _wall(timing: dict) -> dict:
    """An :func:`interleaved` timing's wall-time spread, without its CPU time."""
    return {k: v for k, v in timing.items() if k != "cpu_median_ms"}


def interleaved(ways: dict[str, Callable[[], object]], repeats: int) -> dict[str, dict]:
    """Wall time (median, min, max) and process CPU time (median, all threads) of each way, one
    call of each per round so that every way sees the same machine load; one warm-up round."""
    for way in ways.values():
        way()
    wall: dict[str, list[float]] = {name: [] for name in ways}
    cpu: dict[str, list[float]] = {name: [] for name in ways}
    for _ in range(repeats):
        for name, way in ways.items():
            t0, c0 = time.perf_counter(), time.process_time()
            way()
            wall[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.process_time() - c0) * 1e3)
    return {name: {**_spread(wall[name]), "cpu_median_ms": round(statistics.median(cpu[name]), 3)}
            for name in ways}


# Forward passes in a row per thread where one member alone is timed against one per core: the
# threads' wake-up, a fraction of a pass, would otherwise count as the cores' contention.
_CONTENTION_RUNS = 4


def _runs(member_session, feed: dict) -> None:
    for _ in range(_CONTENTION_RUNS):
        member_session.run(None, feed)


@contextmanager
def execution_ways(paths: Sequence[Path], tensor: np.ndarray, cores: int,
                   providers: Sequence[str] = ("CPUExecutionProvider",)) -> Iterator[tuple[dict, dict, list]]:
    """The ways of running the members ``paths`` on one pre-processed ``tensor`` (see the module
    doc), as calls to time: (ways by name, why each way that cannot run cannot, the sessions)."""
    sessions = [session(Path(p), providers, 1) for p in paths]
    name = sessions[0].get_inputs()[0].name
    feed = {name: tensor}
    ways: dict[str, Callable[[], object]] = {}
    unavailable: dict[str, str] = {}
    per_core = [sessions[t % len(sessions)] for t in range(cores)]
    with ThreadPoolExecutor(max_workers=len(sessions)) as pool, ThreadPoolExecutor(max_workers=cores) as limited:
        ways["sessions_concurrent"] = lambda: [f.result() for f in [pool.submit(s.run, None, feed) for s in sessions]]
        ways["sessions_cores_at_once"] = lambda: [f.result() for f in [limited.submit(s.run, None, feed)
                                                                       for s in sessions]]
        ways["sessions_sequential"] = lambda: [s.run(None, feed) for s in sessions]
        ways["one_member"] = lambda: _runs(sessions[0], feed)
        ways["one_member_per_core"] = lambda: [f.result() for f in [limited.submit(_runs, s, feed) for s in per_core]]
        try:
            fused = session(fused_model(paths).SerializeToString(), providers, cores)
            ways["fused"] = lambda: fused.run(None, feed)
        except (ImportError, InputError) as exc:
            unavailable["fused"] = str(exc).splitlines()[0][:200]
        if len({Path(p).resolve() for p in paths}) == 1:
            try:
                batched = session(batched_model(paths[0]).SerializeToString(), providers, cores)
                batch = np.repeat(tensor, len(paths), axis=0)
                batched.run(None, {name: batch})
                ways["batched"] = lambda: batched.run(None, {name: batch})
            except (ImportError, InputError) as exc:
                unavailable["batched"] = str(exc).splitlines()[0][:200]
            except Exception as exc:  # noqa: BLE001 - ORT's own errors: a graph that fixes its batch size
                unavailable["batched"] = f"the model does not take a batch ({str(exc).splitlines()[0][:160]})"
        else:
            unavailable["batched"] = "the members have distinct weights: they cannot share a batch"
        yield ways, unavailable, sessions


def _execution_summary(timed: dict[str, dict], unavailable: dict[str, str], sessions: list, cores: int) -> dict:
    """The ways' timings (:func:`execution_ways`, timed by :func:`interleaved`), the fastest, the
    cores' contention and the fused graph against the sessions all at once."""
    timed = dict(timed)
    contention = {way: timed.pop(way) for way in ("one_member", "one_member_per_core")}
    fastest = min(timed, key=lambda way: timed[way]["median_ms"])
    out = {**timed, **{way: {"unavailable": why} for way, why in unavailable.items()}, "fastest": fastest,
           "contention": {**contention, "parallel_speedup": round(
               cores * contention["one_member"]["median_ms"] / contention["one_member_per_core"]["median_ms"], 3)},
           "threads": {"sessions": 1, "fused": cores, "batched": cores},
           "providers": sorted({p for s in sessions for p in s.get_providers()[:1]})}
    if "fused" in timed:   # against the ensemble's own way of running its members
        out["fused_over_sessions_concurrent"] = round(timed["fused"]["median_ms"]
                                                      / timed["sessions_concurrent"]["median_ms"], 3)
    return out


def execution_modes(paths: Sequence[Path], tensor: np.ndarray, repeats: int, cores: int,
                    providers: Sequence[str] = ("CPUExecutionProvider",)) -> dict:
    """Inference only of the members ``paths`` on one pre-processed ``tensor``, each way (see the
    module doc), and which was fastest by median; a way that cannot run says why instead."""
    with execution_ways(paths, tensor, cores, providers) as (ways, unavailable, sessions):
        return _execution_summary(interleaved(ways, repeats), unavailable, sessions, cores)


def run_configured(resolved, *, image: str | Path | None = None, repeats: int = 20, cores: int = CORES) -> dict:
    """Member and per-frame latency of the ensemble ``resolved`` (a :class:`sotif.config.ResolvedConfig`)
    configures, on ``cores`` cores (see the module doc)."""
    from sotif.config import open_ensemble

    if repeats < 1:
        raise InputError("the ensemble benchmark needs --repeats >= 1")
    frame = bench_frame(image)
    config = resolved.config
    e = config.ensemble
    with pinned_cores(cores) as pinned:
        ensemble = open_ensemble(resolved)
        try:
            if not all(isinstance(m, OnnxDetector) for m in ensemble.members):
                raise InputError("the ensemble benchmark times ONNX members only")
            providers = resolve_providers(e.device)
            specs = list(dict.fromkeys(m.spec for m in ensemble.members))
            tensors = {spec: preprocess(frame, spec)[0] for spec in specs}
            candidates = ensemble.member_candidates(frame)
            detections = ensemble.suppress(candidates)
            objects = ensemble.merge(detections)
            # Each member alone with one intra-op thread, whatever --threads gives the ensemble's.
            alone = [session(Path(m.path), providers, 1) for m in ensemble.members]
            # Everything the ratios divide is timed in the same rounds: a shared machine's speed
            # drifts by tens of per cent within seconds.
            ways: dict[str, Callable[[], object]] = {
                # The scores are derived when asked for: a frame is done when every one is there.
                "frame": lambda: ensemble(frame).scores,
                **{f"member {t}": functools.partial(s.run, None, {m.input_name: tensors[m.spec]})
                   for t, (m, s) in enumerate(zip(ensemble.members, alone))},
                "preprocess": lambda: [preprocess(frame, spec) for spec in specs],
                "members": lambda: ensemble.member_candidates(frame),
                "nms": lambda: ensemble.suppress(candidates),
                "merge_and_scores": lambda: ensemble.merge(detections).scores,
            }
            classes, size = len(ensemble.class_names), len(ensemble)
            used = [m.session.get_providers()[0] for m in ensemble.members]
            with execution_ways([m.path for m in ensemble.members], tensors[specs[0]], len(pinned), providers) \
                    if len(specs) == 1 else nullcontext(({}, {}, [])) as (execution_part, unavailable, sessions):
                timed = interleaved({**ways, **execution_part}, repeats)
                execution = _execution_summary({way: timed[way] for way in execution_part}, unavailable, sessions,
                                               len(pinned)) if execution_part else {
                    "unavailable": "the members take different inputs: each runs in its own session"}
            members = [{"member": t, "layout": m.layout, "onnx": Path(m.path).name,
                        "input": [m.spec.height, m.spec.width], "provider": alone[t].get_providers()[0],
                        "size_bytes": Path(m.path).stat().st_size,
                        **_wall(timed[f"member {t}"])}
                       for t, m in enumerate(ensemble.members)]
            stages = {name: timed[name]["median_ms"] for name in ("preprocess", "members", "nms", "merge_and_scores")}
        finally:
            ensemble.close()
    member_sum = sum(m["median_ms"] for m in members)
    frame_ms = _wall(timed["frame"])
    return {
        "benchmark": "ensemble", "ensemble": list(e.models) or e.manifest, "members": size, "classes": classes,
        "score": config.postprocess.score,
        "image": str(image) if image is not None else "random 1280x720", "frame_size": list(frame.shape[1::-1]),
        "repeats": repeats, "cores": pinned, "threads_per_member": e.threads, "cpu_count": os.cpu_count(),
        "objects": len(objects),
        "per_member": members,
        "members_sum_median_ms": round(member_sum, 3),
        "ensemble_frame": frame_ms,
        "frame_over_members_sum": round(frame_ms["median_ms"] / member_sum, 3),
        # The perception stage against its floor on these cores: every member busy all the time.
        "frame_over_floor": over_floor(frame_ms["median_ms"], member_sum, len(pinned), size),
        # ... and against the floor these cores reach: one member per core runs slower than one
        # alone where the cores share a physical core's units (SMT siblings of a VM) or memory.
        **({"frame_over_parallel_floor": round(
            frame_ms["median_ms"] * execution["contention"]["parallel_speedup"] / member_sum, 3)}
           if "contention" in execution else {}),
        "device": e.device, "providers": used,
        "execution": execution,
        # "members" is pre-processing, the members' forward passes (concurrent) and their decoding.
        "stages_median_ms": {k: round(v, 3) for k, v in stages.items()},
        "goal": {"frame_over_floor_max": FLOOR_RATIO_MAX},
    }


def fused_model(paths: Sequence[str | Path]):
    """One ONNX graph holding the models ``paths`` side by side, all reading the first one's input
    (the models must take the same input); member t's outputs are prefixed ``m{t}_``."""
    import onnx
    from onnx import compose, helper

    nodes, initializers, outputs = [], [], []
    first = shared = None
    for t, path in enumerate(paths):
        base = onnx.load(str(path))
        if first is None:
            first, shared = base, base.graph.input[0]
        elif base.graph.input[0].type != shared.type:
            raise InputError("takes another input than the first member: no fused graph", source=str(path))
        graph = compose.add_prefix(base, f"m{t}_").graph
        own_input = graph.input[0].name
        for node in graph.node:
            for i, name in enumerate(node.input):
                if name == own_input:
                    node.input[i] = shared.name
        nodes += graph.node
        initializers += graph.initializer
        outputs += graph.output
    opsets = {}
    for path in paths[1:]:
        for imp in onnx.load(str(path), load_external_data=False).opset_import:
            opsets[imp.domain] = max(opsets.get(imp.domain, 0), imp.version)
    for imp in first.opset_import:
        opsets[imp.domain] = max(opsets.get(imp.domain, 0), imp.version)
    fused = helper.make_model(helper.make_graph(nodes, "fused_ensemble", [shared], outputs, initializers),
                              opset_imports=[helper.make_opsetid(d, v) for d, v in opsets.items()])
    fused.ir_version = first.ir_version
    return fused


def batched_model(path: str | Path):
    """The model ``path`` with a free batch size on its input and outputs (ONNX Runtime refuses to
    run it where the graph itself fixes the batch, e.g. a reshape to 1 × …)."""
    import onnx

    model = onnx.load(str(path))
    for value in [*model.graph.input[:1], *model.graph.output]:
        value.type.tensor_type.shape.dim[0].dim_param = "batch"
    return model


def run(onnx: str | Path, *, members: int = 5, imgsz: int = 640, image: str | Path | None = None,
        repeats: int = 20, threads: int = 1, device: str = "cpu") -> dict:
    onnx = Path(onnx)
    if not onnx.is_file():
        raise InputError("model not found", source=str(onnx))
    if members < 2 or repeats < 1:
        raise InputError("the ensemble benchmark needs --members >= 2 and --repeats >= 1")
    frame = bench_frame(image)
    with tempfile.TemporaryDirectory(prefix="sotif-bench-") as tmp:
        copies = []
        for t in range(members):
            copies.append(Path(tmp) / f"member{t}.onnx")
            shutil.copyfile(onnx, copies[-1])
        one = Ensemble.from_paths([onnx], threads=threads, device=device)
        ensemble = Ensemble.from_paths(copies, threads=threads, device=device)
        try:
            if one.members[0].spec.height != imgsz:
                raise InputError(f"the model's input is {one.members[0].spec.height} px, not --imgsz {imgsz}",
                                 source=str(onnx))
            member_ms = median_call_ms(lambda: one(frame), repeats)
            ensemble_ms = median_call_ms(lambda: ensemble(frame), repeats)
            objects = len(ensemble(frame))
            tensor, _ = preprocess(frame, one.members[0].spec)
            execution = execution_modes([onnx] * members, tensor, repeats, min(CORES, len(os.sched_getaffinity(0))),
                                        resolve_providers(device))
        finally:
            one.close()
            ensemble.close()
    budget = members * member_ms + OVERHEAD_MS
    separate, fused = execution["sessions_sequential"]["median_ms"], execution["fused"].get("median_ms")
    return {
        "benchmark": "ensemble", "model": str(onnx), "members": members, "imgsz": imgsz,
        "image": str(image) if image is not None else "random 1280x720", "repeats": repeats,
        "threads_per_member": threads, "cpu_count": os.cpu_count(), "objects": objects, "device": device,
        "member_median_ms": round(member_ms, 3),
        "ensemble_median_ms": round(ensemble_ms, 3),
        "ensemble_over_member": round(ensemble_ms / member_ms, 3),
        "budget_ms": round(budget, 3),
        "within_budget": ensemble_ms <= budget,
        "inference_only": {"separate_sessions_median_ms": separate, "fused_graph_median_ms": fused,
                           "fused_over_separate": None if fused is None else round(fused / separate, 3),
                           **execution},
        "goal": {"ensemble_ms_max": f"members x member_median_ms + {OVERHEAD_MS} ms"},
    }

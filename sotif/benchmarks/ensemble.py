"""``sotif bench ensemble``: per-frame latency of a Deep Ensemble, two ways.

A configured ensemble (:func:`run_configured`: ``--ensemble coco-mixed``, ``builtin``, a manifest or
``--models``): each member's single-thread forward pass at its own input size
(:func:`~sotif.perception.backends.onnx.member_latency`, with the member's layout), and the whole
ensemble per frame — pre-processing, the members, NMS, BSAS-excl and every risk score — with the
process pinned to a number of cores (2: the machine the loop is sized for), as median and min–max
over the repeats, and the stages' medians.

One model replicated T times (:func:`run`, ``--onnx``): both go through the whole runner on the same
image. The T members are T copies of one exported model in T sessions, as T trained members
would be. The goal is the ensemble's overhead: at most T × one member + 2 ms. For comparison, the
T members are also fused into one ONNX graph with one shared input, and its inference alone is
timed against the T separate sessions' inference.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sotif.data.sources import read_image
from sotif.errors import InputError
from sotif.perception.backends.onnx import OnnxDetector, member_latency, preprocess
from sotif.perception.ensemble import Ensemble
from sotif.timing import call_times_ms, median_call_ms

OVERHEAD_MS = 2.0
CORES = 2   # the machine the online loop is sized for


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


def _spread(times: Sequence[float]) -> dict:
    return {"median_ms": round(statistics.median(times), 3), "min_ms": round(min(times), 3),
            "max_ms": round(max(times), 3)}


def run_configured(resolved, *, image: str | Path | None = None, repeats: int = 20, cores: int = CORES) -> dict:
    """Member and per-frame latency of the ensemble ``resolved`` (a :class:`sotif.config.ResolvedConfig`)
    configures, on ``cores`` cores (see the module doc)."""
    from sotif.config import open_ensemble

    if repeats < 1:
        raise InputError("the ensemble benchmark needs --repeats >= 1")
    frame = bench_frame(image)
    config = resolved.config
    with pinned_cores(cores) as pinned:
        ensemble = open_ensemble(resolved)
        try:
            if not all(isinstance(m, OnnxDetector) for m in ensemble.members):
                raise InputError("the ensemble benchmark times ONNX members only")
            members = [{"member": t, "layout": m.layout, **member_latency(m.path, repeats, threads=1, layout=m.layout)}
                       for t, m in enumerate(ensemble.members)]
            # The scores are derived when asked for: a frame is done when every one is there.
            per_frame = call_times_ms(lambda: ensemble(frame).scores, repeats)
            specs = list(dict.fromkeys(m.spec for m in ensemble.members))
            candidates = ensemble.member_candidates(frame)
            detections = ensemble.suppress(candidates)
            objects = ensemble.merge(detections)
            stages = {
                "preprocess": median_call_ms(lambda: [preprocess(frame, spec) for spec in specs], repeats),
                "members": median_call_ms(lambda: ensemble.member_candidates(frame), repeats),
                "nms": median_call_ms(lambda: ensemble.suppress(candidates), repeats),
                "merge_and_scores": median_call_ms(lambda: ensemble.merge(detections).scores, repeats),
            }
            classes, size = len(ensemble.class_names), len(ensemble)
        finally:
            ensemble.close()
    e = config.ensemble
    member_sum = sum(m["median_ms"] for m in members)
    frame_ms = _spread(per_frame)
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
        # "members" is pre-processing, the members' forward passes (concurrent) and their decoding.
        "stages_median_ms": {k: round(v, 3) for k, v in stages.items()},
    }


def fused_model(path: Path, members: int):
    """One ONNX graph holding ``members`` copies of the model, all reading the one input."""
    import onnx
    from onnx import compose, helper

    base = onnx.load(str(path))
    shared = base.graph.input[0]
    nodes, initializers, outputs = [], [], []
    for t in range(members):
        graph = compose.add_prefix(base, f"m{t}_").graph
        own_input = graph.input[0].name
        for node in graph.node:
            for i, name in enumerate(node.input):
                if name == own_input:
                    node.input[i] = shared.name
        nodes += graph.node
        initializers += graph.initializer
        outputs += graph.output
    fused = helper.make_model(helper.make_graph(nodes, "fused_ensemble", [shared], outputs, initializers),
                              opset_imports=base.opset_import)
    fused.ir_version = base.ir_version
    return fused


def run(onnx: str | Path, *, members: int = 5, imgsz: int = 640, image: str | Path | None = None,
        repeats: int = 20, threads: int = 1) -> dict:
    import onnx as onnx_lib
    import onnxruntime as ort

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
        one = Ensemble.from_paths([onnx], threads=threads)
        ensemble = Ensemble.from_paths(copies, threads=threads)
        try:
            if one.members[0].spec.height != imgsz:
                raise InputError(f"the model's input is {one.members[0].spec.height} px, not --imgsz {imgsz}",
                                 source=str(onnx))
            member_ms = median_call_ms(lambda: one(frame), repeats)
            ensemble_ms = median_call_ms(lambda: ensemble(frame), repeats)
            objects = len(ensemble(frame))
            tensor, _ = preprocess(frame, one.members[0].spec)
            single = one.members[0]
            separate_ms = median_call_ms(lambda: [single.session.run(None, {single.input_name: tensor})
                                              for _ in range(members)], repeats)
            fused_path = Path(tmp) / "fused.onnx"
            onnx_lib.save(fused_model(onnx, members), str(fused_path))
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            fused = ort.InferenceSession(str(fused_path), options, providers=["CPUExecutionProvider"])
            fused_ms = median_call_ms(lambda: fused.run(None, {fused.get_inputs()[0].name: tensor}), repeats)
        finally:
            one.close()
            ensemble.close()
    budget = members * member_ms + OVERHEAD_MS
    return {
        "benchmark": "ensemble", "model": str(onnx), "members": members, "imgsz": imgsz,
        "image": str(image) if image is not None else "random 1280x720", "repeats": repeats,
        "threads_per_member": threads, "cpu_count": os.cpu_count(), "objects": objects,
        "member_median_ms": round(member_ms, 3),
        "ensemble_median_ms": round(ensemble_ms, 3),
        "ensemble_over_member": round(ensemble_ms / member_ms, 3),
        "budget_ms": round(budget, 3),
        "within_budget": ensemble_ms <= budget,
        "inference_only": {"separate_sessions_median_ms": round(separate_ms, 3),
                           "fused_graph_median_ms": round(fused_ms, 3),
                           "fused_over_separate": round(fused_ms / separate_ms, 3)},
        "goal": {"ensemble_ms_max": f"members x member_median_ms + {OVERHEAD_MS} ms"},
    }

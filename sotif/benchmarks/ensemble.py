"""``sotif bench ensemble``: per-frame latency of a T-member Deep Ensemble vs one member.

Both go through the whole runner (pre-processing, inference, NMS, BSAS-excl, entropy) on the same
image. The T members are T copies of one exported model in T sessions, as T trained members
would be. The goal is the ensemble's overhead: at most T × one member + 2 ms. For comparison, the
T members are also fused into one ONNX graph with one shared input, and its inference alone is
timed against the T separate sessions' inference.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from sotif.data.sources import read_image
from sotif.errors import InputError
from sotif.perception.backends.onnx import preprocess
from sotif.perception.ensemble import Ensemble
from sotif.timing import median_call_ms

OVERHEAD_MS = 2.0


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
    frame = read_image(image) if image is not None else \
        np.random.default_rng(0).integers(0, 256, (720, 1280, 3), dtype=np.uint8)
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

"""Tiny ONNX detectors with known outputs, built by the test suite itself (no weights shipped).

The graph adds 0 × mean(input) to a constant head output, so the output does not depend on the
image but the input is a real graph input (ONNX Runtime must be fed a correctly shaped tensor).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def constant_head_model(path: Path, head: np.ndarray, *, imgsz: int | tuple[int, int] = 64,
                        metadata: dict | None = None, dynamic: bool = False) -> Path:
    head = np.asarray(head, dtype=np.float32)
    h, w = (imgsz, imgsz) if isinstance(imgsz, int) else imgsz
    if dynamic:
        h, w = "H", "W"
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, h, w])
    out_shape = ["B"] + ["N"] * (head.ndim - 1) if dynamic else list(head.shape)
    out = helper.make_tensor_value_info("output0", TensorProto.FLOAT, out_shape)
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["head", "z"], ["output0"]),
    ]
    graph = helper.make_graph(nodes, "constant_head", [inp], [out], initializer=[
        numpy_helper.from_array(head, "head"), numpy_helper.from_array(np.zeros((), np.float32), "zero")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    for k, v in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))
    return path


def ultralytics_head(boxes_cxcywh: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """(1, 4+C, N) from N rows of cx cy w h and C probabilities."""
    return np.concatenate([boxes_cxcywh, probs], axis=1).T[None]


def yolov5_head(boxes_cxcywh: np.ndarray, objectness: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """(1, N, 5+C)."""
    return np.concatenate([boxes_cxcywh, objectness[:, None], probs], axis=1)[None]

"""Tiny ONNX detectors with known outputs, built by the test suite itself (no weights shipped).

The graph adds 0 × mean(input) to a constant head output, so the output does not depend on the
image but the input is a real graph input (ONNX Runtime must be fed a correctly shaped tensor).
A list of heads makes a model with one output per head, in that order (GFL heads have several).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def constant_head_model(path: Path, head: np.ndarray | Sequence[np.ndarray], *,
                        imgsz: int | tuple[int, int] = 64, metadata: dict | None = None,
                        dynamic: bool = False) -> Path:
    heads = [np.asarray(h, dtype=np.float32) for h in head] if isinstance(head, (list, tuple)) else [
        np.asarray(head, dtype=np.float32)]
    h, w = (imgsz, imgsz) if isinstance(imgsz, int) else imgsz
    if dynamic:
        h, w = "H", "W"
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, h, w])
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
    ]
    outputs, initializers = [], [numpy_helper.from_array(np.zeros((), np.float32), "zero")]
    for k, array in enumerate(heads):
        out_shape = ["B"] + [f"N{k}_{d}" for d in range(array.ndim - 1)] if dynamic else list(array.shape)
        outputs.append(helper.make_tensor_value_info(f"output{k}", TensorProto.FLOAT, out_shape))
        nodes.append(helper.make_node("Add", [f"head{k}", "z"], [f"output{k}"]))
        initializers.append(numpy_helper.from_array(array, f"head{k}"))
    graph = helper.make_graph(nodes, "constant_head", [inp], outputs, initializer=initializers)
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


def yolox_head(strides_cells: Sequence[int], rows: dict[int, Sequence[float]], num_classes: int) -> np.ndarray:
    """(1, N, 5+C) of zeros over grids of ``strides_cells`` cells each, with ``rows`` (index → raw
    x, y, log w, log h, objectness, C class probabilities) set."""
    head = np.zeros((1, sum(strides_cells), 5 + num_classes), np.float32)
    for index, values in rows.items():
        head[0, index] = values
    return head


def one_hot_logits(*bins: int | Sequence[int], reg_max: int = 7) -> np.ndarray:
    """4·(reg_max+1) distribution logits, one side after another: each side's weight spread evenly
    over the bins named for it (a bin number, a list of them, or all of them for an empty list)."""
    logits = np.full((4, reg_max + 1), -100.0, np.float32)   # exp(-100 - 0) underflows to 0 in float32
    for side, chosen in enumerate(bins):
        chosen = [chosen] if isinstance(chosen, int) else (list(chosen) or list(range(reg_max + 1)))
        logits[side, chosen] = 0.0
    return logits.ravel()


def gfl_heads(cells: Sequence[int], num_classes: int, rows: dict[int, tuple[np.ndarray, Sequence[float]]],
              order: str = "pairs") -> list[np.ndarray]:
    """GFL outputs, per stride (1, N_s, C) class scores of 0 and (1, N_s, 32) logits of bin 0, with
    ``rows`` (global cell index → distribution logits, class scores) set. ``order`` is how the graph
    lists them: ``pairs`` (distributions then scores, stride by stride: NanoDet) or ``grouped``
    (every stride's scores, then every stride's distributions: PP-PicoDet)."""
    scores = [np.zeros((1, n, num_classes), np.float32) for n in cells]
    dists = [np.tile(one_hot_logits(0, 0, 0, 0), (1, n, 1)) for n in cells]
    starts = np.cumsum([0, *cells])
    for index, (logits, probs) in rows.items():
        level = int(np.searchsorted(starts, index, side="right")) - 1
        dists[level][0, index - starts[level]] = logits
        scores[level][0, index - starts[level]] = probs
    if order == "pairs":
        return [a for pair in zip(dists, scores) for a in pair]
    return scores + dists

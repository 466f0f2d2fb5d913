"""PyTorch YOLO checkpoint → ONNX that the core's ONNX backend reads, checked against the framework.

The graph is the framework's eval-mode network up to its decoded dense output (no NMS): every
candidate box with its whole class-probability vector, which the ensemble needs. Metadata keys
follow ultralytics' exports so either reader understands them: ``names`` (a Python dict literal),
``imgsz`` (``[h, w]``), ``stride``, ``task``, plus ``layout`` (a name from the core's layout registry,
:mod:`sotif.perception.layouts`: ``ultralytics`` = ``(B, 4+C, N)``, ``yolov5`` = ``(B, N, 5+C)``) and
``framework``.

Every export is verified: the ONNX model and the framework model see the same images and their
outputs must agree to :data:`PARITY_TOLERANCE` (probabilities as they are, boxes as fractions of
the input size), or the export fails and leaves no file.
"""

from __future__ import annotations

import importlib
import os
import time
import warnings
from pathlib import Path

import numpy as np

from sotif.errors import InputError
from sotif.perception.layouts import get_layout
from sotif.training.checkpoint import inspect_checkpoint, require_trust

PARITY_TOLERANCE = 1e-4
OPSET = 17
_BACKENDS = {"yolov5": "sotif.training.yolov5_torch",
             "ultralytics": "sotif.training.ultralytics_torch"}


def backend(framework: str):
    """The PyTorch backend module of ``framework`` (imported on first use: it imports torch)."""
    if framework not in _BACKENDS:
        raise InputError(f"unknown framework {framework!r} (choose from {', '.join(_BACKENDS)})")
    return importlib.import_module(_BACKENDS[framework])


def load_checkpoint(path: str | Path, *, trusted: bool):
    """A checkpoint of either framework as a :class:`~sotif.training.torch_common.LoadedModel`."""
    info = inspect_checkpoint(path)
    require_trust(info, trusted)  # before the framework is even imported
    return backend(info.framework).load(info, trusted)


def image_size(imgsz: int | tuple[int, int] | list[int], stride: int) -> tuple[int, int]:
    h, w = (imgsz, imgsz) if isinstance(imgsz, int) else tuple(imgsz)
    if h <= 0 or w <= 0 or h % stride or w % stride:
        raise InputError(f"image size {h}x{w} must be positive multiples of the model's stride {stride}")
    return int(h), int(w)


def onnx_metadata(loaded, size: tuple[int, int]) -> dict[str, str]:
    return {
        "description": f"{loaded.framework} detector exported by sotif from {Path(loaded.source).name}",
        "task": "detect",
        "framework": loaded.framework,
        "layout": get_layout(loaded.layout).name,   # a layout the core can read back, or no export
        "stride": str(loaded.stride),
        "imgsz": str(list(size)),
        "names": str(loaded.names),
    }


def _session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1  # a check, not a benchmark: leave the cores to the others
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def channels_last(output: np.ndarray, layout: str) -> np.ndarray:
    """``(B, N, 4 + K)``: one row per candidate, the four box channels first (as in every layout a
    training backend exports), then the probabilities."""
    head = get_layout(layout)
    return np.stack([head.rows(image) for image in output])


def parity(module, onnx_path: Path, images: np.ndarray, layout: str) -> dict[str, float]:
    """How far the ONNX model's output is from the framework's on ``images`` (largest differences).

    ``boxes`` is in fractions of the input size: float32 pixel coordinates near 640 resolve only
    ~6e-5 px, and two correct float32 evaluations (different summation order) differ by ~1e-3 px.
    """
    import torch

    with torch.no_grad():
        expected = module(torch.from_numpy(images)).numpy()
    got = _session(onnx_path).run(None, {"images": images})[0]
    if got.shape != expected.shape:
        raise InputError(f"ONNX output shape {got.shape} differs from the framework's {expected.shape}",
                         source=str(onnx_path))
    diff = channels_last(np.abs(got.astype(np.float64) - expected), layout)
    boxes_px = float(diff[..., :4].max())
    return {"probabilities": float(diff[..., 4:].max()), "boxes": boxes_px / max(images.shape[2:]),
            "boxes_px": boxes_px}


def export_onnx(checkpoint: str | Path, output: str | Path, *, imgsz=640, trusted: bool = False) -> dict:
    """Export ``checkpoint`` to ``output`` and verify it; returns a JSON-ready report."""
    started = time.perf_counter()
    loaded = load_checkpoint(checkpoint, trusted=trusted)
    import onnx
    import torch

    from sotif.training.torch_common import raw_output

    size = image_size(imgsz, loaded.stride)
    module = raw_output(torch)(loaded.module).eval()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(output.name + ".tmp")
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # The tracer warns about the heads' shape checks (constant for a fixed input size, as
            # intended) and that this exporter is the legacy one (the one needing no extra package).
            warnings.simplefilter("ignore", category=torch.jit.TracerWarning)
            warnings.simplefilter("ignore", category=DeprecationWarning)
            torch.onnx.export(
                module, torch.zeros(1, 3, *size), str(tmp), input_names=["images"], output_names=["output0"],
                opset_version=OPSET, dynamic_axes={"images": {0: "batch"}, "output0": {0: "batch"}},
                do_constant_folding=True, dynamo=False)
        model = onnx.load(str(tmp))
        for key, value in onnx_metadata(loaded, size).items():
            model.metadata_props.add(key=key, value=value)
        onnx.save(model, str(tmp))
        # Two different images in one batch: also proves the batch axis really is dynamic.
        images = np.random.default_rng(0).random((2, 3, *size), dtype=np.float32)
        diff = parity(module, tmp, images, loaded.layout)
        worst = max(diff["probabilities"], diff["boxes"])
        if not worst <= PARITY_TOLERANCE:
            raise InputError(f"the ONNX export differs from the {loaded.framework} model by {worst:.3g} "
                             f"(> {PARITY_TOLERANCE}); not written", source=str(checkpoint))
        os.replace(tmp, output)
    finally:
        tmp.unlink(missing_ok=True)
    return {
        "onnx": str(output), "source": str(checkpoint), "framework": loaded.framework, "layout": loaded.layout,
        "classes": len(loaded.names), "imgsz": list(size), "stride": loaded.stride,
        "max_abs_diff": diff, "tolerance": PARITY_TOLERANCE, "seconds": round(time.perf_counter() - started, 2),
    }

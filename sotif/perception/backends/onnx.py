"""ONNX Runtime detector backend: a model file, its metadata and its head layout.

The head layouts (ultralytics, yolov5, fastestdet, yolox, nanodet, picodet, and any registered
later) live in :mod:`sotif.perception.layouts`; this module reads the model, finds its input size,
layout, pre-processing and class names, and runs it. Each detector returns raw candidates with
their full class vector, in original-image pixels; NMS happens afterwards, per member
(:mod:`sotif.quantify.nms`).
"""

from __future__ import annotations

import ast
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from sotif.data.limits import check_input_size
from sotif.errors import InputError
from sotif.perception.detector import (
    PREPROCESS_KEYS,
    InputSpec,
    Transform,
    TwoPhaseDetector,
    preprocess,  # noqa: F401 - its import path before detector.py
)
from sotif.perception.layouts import resolve_layout
from sotif.quantify.types import MemberDetections, validate_member
from sotif.timing import call_times_ms

PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
_DEFAULT_IMGSZ = 640
# Pre-processing in ONNX metadata: "preprocess" names the resize (as sotif's exports always wrote
# it), "preprocess.<key>" the rest; the prefix keeps clear of other exporters' keys ("channels").
METADATA_KEYS = {"resize": "preprocess", **{key: f"preprocess.{key}" for key in PREPROCESS_KEYS if key != "resize"}}


def _parse_names(text: str, source: str) -> list[str]:
    """The metadata's ``names``: a list, or a dict of class index → name."""
    try:
        value = ast.literal_eval(text)  # a literal only: never executes code
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        value = None
    if isinstance(value, dict) and all(isinstance(k, int) and not isinstance(k, bool) for k in value):
        return [str(value[k]) for k in sorted(value)]
    if isinstance(value, (list, tuple)):
        return [str(v) for v in value]
    raise InputError(f"metadata names must be a list of class names or a dict of class index → name, "
                     f"got {text[:80]!r}", source=source)


def _metadata_imgsz(text: str, source: str) -> tuple[int, int]:
    """The metadata's ``imgsz``: one size (square) or [H, W], each a positive integer."""
    try:
        value = ast.literal_eval(text)   # a literal only: never executes code
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        value = None
    sizes = [value, value] if isinstance(value, int) else list(value) if isinstance(value, (list, tuple)) else []
    if len(sizes) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in sizes):
        raise InputError(f"metadata imgsz must be a positive integer or [H, W] of them, got {text[:80]!r}",
                         source=source)
    return sizes[0], sizes[1]


def _sidecar_names(model_path: Path, num_classes: int) -> list[str] | None:
    """A names file beside the model: ``<stem>.names``, else any ``*.names``/``classes.txt`` that fits."""
    candidates = [model_path.with_suffix(".names")]
    candidates += sorted(p for p in model_path.parent.glob("*.names") if p not in candidates)
    candidates.append(model_path.parent / "classes.txt")
    for path in candidates:
        if path.is_file():
            names = [ln.strip() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
            if len(names) == num_classes:
                return names
    return None


def session(model: Path | bytes, providers: Sequence[str], threads: int):
    """An ONNX Runtime session of a model file (or a serialised model) with ``threads`` intra-op
    threads. Idle pool threads do not spin: on the loop's two cores a spinning thread would take
    its time from rendering and planning."""
    import onnxruntime as ort

    source = "<in-memory model>" if isinstance(model, bytes) else str(model)
    if not isinstance(model, bytes):
        if not model.is_file():
            raise InputError("model file not found", source=source)
        if model.stat().st_size == 0:
            raise InputError("model file is empty (0 bytes)", source=source)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(model if isinstance(model, bytes) else source, sess_options=options,
                                    providers=list(providers))
    except Exception as exc:  # noqa: BLE001 - ORT raises its own exception types for every malformed file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"not a loadable ONNX model ({first[:200]})", source=source) from None


def resolve_providers(device: str) -> list[str]:
    """``cpu`` (default), ``cuda``, ``tensorrt`` or ``auto`` → ONNX Runtime provider list."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    if device == "auto":
        return [p for p in (PROVIDERS["tensorrt"], PROVIDERS["cuda"]) if p in available] + [PROVIDERS["cpu"]]
    if device not in PROVIDERS:
        raise InputError(f"unknown device {device!r}; choose from auto, {', '.join(PROVIDERS)}")
    wanted = PROVIDERS[device]
    if wanted not in available:
        raise InputError(f"device {device!r} is not available in this ONNX Runtime "
                         f"(available: {', '.join(available)})")
    return [wanted] + ([PROVIDERS["cpu"]] if wanted != PROVIDERS["cpu"] else [])


class OnnxDetector(TwoPhaseDetector):
    """One ensemble member: an ONNX model, its input spec, head layout and class names.

    Its pre-processing is its layout's, with the model metadata's keys (:data:`METADATA_KEYS`) laid
    over it, then ``preprocessing`` (e.g. a manifest entry's, already checked against its file).
    """

    def __init__(self, path: str | Path, *, layout: str | None = None,
                 class_names: Sequence[str] | None = None, preprocessing: Mapping[str, object] | None = None,
                 imgsz: int | tuple[int, int] | None = None, providers: Sequence[str] = ("CPUExecutionProvider",),
                 threads: int = 1, name: str | None = None):
        self.path = Path(path)
        self.name = name or str(self.path)
        self.providers, self.threads = list(providers), threads
        self.session = session(self.path, providers, threads)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise InputError("expected one image input of shape (1, 3, H, W)", source=self.name)
        self.input_name = inputs[0].name
        meta = self.session.get_modelmeta().custom_metadata_map
        height, width = self._input_size(inputs[0].shape, meta, imgsz)
        shapes = self._output_shapes(height, width)
        stated_names = _parse_names(meta["names"], self.name) if "names" in meta and class_names is None else None
        known = len(class_names) if class_names is not None else len(stated_names or [])
        self.head = resolve_layout(shapes, layout or meta.get("layout"), known, source=self.name)
        self.layout = self.head.name
        self.num_classes = self.head.num_classes(self.head.joined_shape(shapes))
        names = list(class_names) if class_names is not None else (
            stated_names or _sidecar_names(self.path, self.num_classes))
        if names is None:
            names = [f"class{i}" for i in range(self.num_classes)]
        if len(names) != self.num_classes:
            raise InputError(f"{len(names)} class names for a model with {self.num_classes} classes",
                             source=self.name)
        self.class_names = tuple(names)
        stated = {key: meta[spelled] for key, spelled in METADATA_KEYS.items() if spelled in meta}
        spec = InputSpec.of_layout(self.head, height, width).stated(stated, self.name, METADATA_KEYS.get)
        self.spec = spec.stated(preprocessing or {}, self.name)

    def _input_size(self, shape, meta, imgsz) -> tuple[int, int]:
        if imgsz is not None:
            size = (imgsz, imgsz) if isinstance(imgsz, int) else tuple(imgsz)
        elif isinstance(shape[2], int) and isinstance(shape[3], int) and shape[2] > 0 and shape[3] > 0:
            size = (shape[2], shape[3])
        elif "imgsz" in meta:
            size = _metadata_imgsz(meta["imgsz"], self.name)
        else:
            size = (_DEFAULT_IMGSZ, _DEFAULT_IMGSZ)
        check_input_size(*size, source=self.name)
        return size

    def _output_shapes(self, height: int, width: int) -> list[tuple[int, ...]]:
        shapes = [output.shape for output in self.session.get_outputs()]
        if all(isinstance(d, int) and d > 0 for shape in shapes for d in shape):
            return [tuple(shape) for shape in shapes]
        # Symbolic dimensions: one probe run tells the real shapes.
        return [output.shape for output in self.infer(np.zeros((1, 3, height, width), dtype=np.float32))]

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        """The model's raw outputs for one pre-processed tensor (ONNX Runtime releases the
        interpreter's lock meanwhile): what :meth:`decode` reads."""
        if self.session is None:
            raise RuntimeError(f"{self.name} is closed")
        try:
            return self.session.run(None, {self.input_name: tensor})
        except Exception as exc:  # noqa: BLE001 - ORT's own types: the model fails on a valid input
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"ONNX Runtime failed to run the model ({first[:200]})", source=self.name) from None

    def candidates(self, tensor: np.ndarray, transform: Transform, member: int = 0,
                   name: str | None = None, min_score: float = 0.0) -> MemberDetections:
        """Raw candidates (before NMS) of one pre-processed image, boxes in original pixels."""
        return self.decode(self.infer(tensor), transform, member, name, min_score)

    def decode(self, outputs: Sequence[np.ndarray], transform: Transform, member: int = 0,
               name: str | None = None, min_score: float = 0.0) -> MemberDetections:
        """The candidates in :meth:`infer`'s ``outputs``, boxes in original pixels.

        Every candidate is validated (NaN, range), then those whose winning class scores below
        ``min_score`` are dropped before the float64 copy: a 640 px YOLO head has 25,200 rows.
        """
        try:
            boxes, probs = self.head.decode(self.head.join(outputs)[0], self.spec)
        except InputError as exc:   # the layout's complaint, about this member
            raise InputError(str(exc), source=name or self.name) from None
        best = validate_member(boxes, probs, name or self.name)
        if min_score > 0.0:
            keep = best >= min_score
            boxes, probs = boxes[keep], probs[keep]
        return MemberDetections.validated(transform.to_original(boxes.astype(np.float64)), probs, member,
                                          name or self.name)

    def __getstate__(self) -> dict:
        """The detector with its model's bytes in place of the session: it unpickles on a machine
        that does not have ``path`` (a worker of a cluster)."""
        state = dict(self.__dict__)
        state["session"] = None
        state["model"] = self.path.read_bytes()
        return state

    def __setstate__(self, state: dict) -> None:
        model = state.pop("model")
        self.__dict__.update(state)
        self.session = session(model, self.providers, self.threads)

    def close(self) -> None:
        """Release the ONNX Runtime session (a run still in flight keeps it until it returns)."""
        self.session = None


def member_latency(path: str | Path, repeats: int = 100, threads: int = 1, layout: str | None = None,
                   providers: Sequence[str] = ("CPUExecutionProvider",)) -> dict:
    """Median (and min, max) ONNX Runtime time of one member's forward pass at its own input size,
    and the provider its session actually got."""
    det = OnnxDetector(path, threads=threads, layout=layout, providers=providers)
    tensor = np.random.default_rng(0).random((1, 3, det.spec.height, det.spec.width), dtype=np.float32)
    times = call_times_ms(lambda: det.session.run(None, {det.input_name: tensor}), repeats)
    provider = det.session.get_providers()[0]
    det.close()
    return {"onnx": Path(path).name, "input": [det.spec.height, det.spec.width], "provider": provider,
            "size_bytes": Path(path).stat().st_size, "median_ms": round(statistics.median(times), 3),
            "min_ms": round(min(times), 3), "max_ms": round(max(times), 3)}

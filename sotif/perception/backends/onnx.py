"""ONNX Runtime detector backend for the head layouts users actually have.

``ultralytics``  (B, 4+C, N): cx, cy, w, h in input pixels, then C per-class sigmoid
                 probabilities (YOLOv5u/v8/11 exports, and sotif's own built-in members).
``yolov5``       (B, N, 5+C): cx, cy, w, h in input pixels, objectness, C class probabilities;
                 the class vector reported is objectness × class probability, as YOLOv5 scores.
``fastestdet``   (B, 5+C, H, W): one candidate per grid cell: objectness, tanh centre offsets,
                 sigmoid width/height as image fractions, C softmax class scores; the class vector
                 is objectness^0.6 · score^0.4 per class (the authors' ranking, applied per class).

Each detector returns raw candidates with their full class vector, in original-image pixels;
NMS happens afterwards, per member (:mod:`sotif.quantify.nms`).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np

from sotif.errors import InputError
from sotif.quantify.types import MemberDetections, validate_member
from sotif.timing import median_call_ms

LAYOUTS = ("ultralytics", "yolov5", "fastestdet")
Layout = Literal["ultralytics", "yolov5", "fastestdet"]
Resize = Literal["letterbox", "resize"]

PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
_DEFAULT_IMGSZ = 640
_LETTERBOX_PAD = 114


@dataclass(frozen=True)
class InputSpec:
    """What a model expects; detectors with equal specs share one pre-processed tensor."""

    height: int
    width: int
    resize: Resize
    channels: Literal["rgb", "bgr"]


@dataclass(frozen=True)
class Transform:
    """How input-pixel boxes map back to the original image."""

    scale_x: float
    scale_y: float
    pad_x: float
    pad_y: float
    width: int
    height: int

    def to_original(self, boxes: np.ndarray) -> np.ndarray:
        out = np.empty_like(boxes)
        # Fancy-indexed views are copies: assign the clipped values back rather than clip in place.
        out[:, [0, 2]] = np.clip((boxes[:, [0, 2]] - self.pad_x) / self.scale_x, 0, self.width)
        out[:, [1, 3]] = np.clip((boxes[:, [1, 3]] - self.pad_y) / self.scale_y, 0, self.height)
        return out


def preprocess(image: np.ndarray, spec: InputSpec) -> tuple[np.ndarray, Transform]:
    """BGR uint8 image → (1, 3, H, W) float32 in [0, 1] per the spec, and its back-transform."""
    h, w = image.shape[:2]
    if spec.resize == "letterbox":
        r = min(spec.height / h, spec.width / w)
        nw, nh = int(round(w * r)), int(round(h * r))
        pad_x, pad_y = (spec.width - nw) / 2, (spec.height - nh) / 2
        resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else image
        top, left = int(round(pad_y - 0.1)), int(round(pad_x - 0.1))
        canvas = np.full((spec.height, spec.width, 3), _LETTERBOX_PAD, dtype=np.uint8)
        canvas[top:top + nh, left:left + nw] = resized
        transform = Transform(r, r, left, top, w, h)
    else:
        canvas = cv2.resize(image, (spec.width, spec.height), interpolation=cv2.INTER_LINEAR)
        transform = Transform(spec.width / w, spec.height / h, 0.0, 0.0, w, h)
    if spec.channels == "rgb":
        canvas = canvas[..., ::-1]
    tensor = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32)
    tensor *= 1.0 / 255.0
    return tensor, transform


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    half = b[:, 2:4] / 2
    return np.concatenate([b[:, :2] - half, b[:, :2] + half], axis=1)


def decode(output: np.ndarray, layout: Layout, spec: InputSpec) -> tuple[np.ndarray, np.ndarray]:
    """One image's raw head output → (boxes xyxy in input pixels, class probabilities)."""
    if layout == "ultralytics":
        rows = output.T                      # (N, 4+C)
        return _cxcywh_to_xyxy(rows[:, :4]), rows[:, 4:]
    if layout == "yolov5":
        return _cxcywh_to_xyxy(output[:, :4]), output[:, 5:] * output[:, 4:5]
    channels, gh, gw = output.shape
    grid_y, grid_x = np.mgrid[0:gh, 0:gw]
    cells = output.reshape(channels, -1)
    cx = (np.tanh(cells[1]) + grid_x.ravel()) / gw * spec.width
    cy = (np.tanh(cells[2]) + grid_y.ravel()) / gh * spec.height
    bw = _sigmoid(cells[3]) * spec.width
    bh = _sigmoid(cells[4]) * spec.height
    boxes = _cxcywh_to_xyxy(np.stack([cx, cy, bw, bh], axis=1))
    obj = np.clip(cells[0], 0.0, 1.0)[:, None]
    scores = np.clip(cells[5:].T, 0.0, 1.0)
    return boxes, obj ** 0.6 * scores ** 0.4


def _parse_names(text: str) -> list[str] | None:
    try:
        value = ast.literal_eval(text)  # a literal only: never executes code
    except (ValueError, SyntaxError):
        return None
    if isinstance(value, dict):
        return [str(value[k]) for k in sorted(value)]
    if isinstance(value, (list, tuple)):
        return [str(v) for v in value]
    return None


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


def _session(path: Path, providers: Sequence[str], threads: int):
    import onnxruntime as ort

    if not path.is_file():
        raise InputError("model file not found", source=str(path))
    if path.stat().st_size == 0:
        raise InputError("model file is empty (0 bytes)", source=str(path))
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=list(providers))
    except Exception as exc:  # ORT raises its own exception types for every malformed file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"not a loadable ONNX model ({first[:200]})", source=str(path)) from None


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


class OnnxDetector:
    """One ensemble member: an ONNX model, its input spec, layout and class names."""

    def __init__(self, path: str | Path, *, layout: Layout | None = None,
                 class_names: Sequence[str] | None = None, resize: Resize | None = None,
                 imgsz: int | tuple[int, int] | None = None, providers: Sequence[str] = ("CPUExecutionProvider",),
                 threads: int = 1, name: str | None = None):
        self.path = Path(path)
        self.name = name or str(self.path)
        self.session = _session(self.path, providers, threads)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise InputError("expected one image input of shape (1, 3, H, W)", source=self.name)
        self.input_name = inputs[0].name
        meta = self.session.get_modelmeta().custom_metadata_map
        height, width = self._input_size(inputs[0].shape, meta, imgsz)
        probe_shape = self._output_shape(height, width)
        self.layout = self._detect_layout(probe_shape, meta, layout, class_names)
        self.num_classes = self._num_classes(probe_shape)
        if self.num_classes < 1:
            raise InputError(f"output shape {probe_shape} leaves no class channels for layout "
                             f"{self.layout!r}", source=self.name)
        names = list(class_names) if class_names is not None else (
            _parse_names(meta["names"]) if "names" in meta else None) or _sidecar_names(self.path, self.num_classes)
        if names is None:
            names = [f"class{i}" for i in range(self.num_classes)]
        if len(names) != self.num_classes:
            raise InputError(f"{len(names)} class names for a model with {self.num_classes} classes",
                             source=self.name)
        self.class_names = tuple(names)
        default_resize: Resize = "resize" if self.layout == "fastestdet" else "letterbox"
        self.spec = InputSpec(height, width, resize or meta.get("preprocess", default_resize),
                              "bgr" if self.layout == "fastestdet" else "rgb")
        if self.spec.resize not in ("letterbox", "resize"):
            raise InputError(f"unknown pre-processing {self.spec.resize!r} in model metadata", source=self.name)

    def _input_size(self, shape, meta, imgsz) -> tuple[int, int]:
        if imgsz is not None:
            return (imgsz, imgsz) if isinstance(imgsz, int) else tuple(imgsz)
        h, w = shape[2], shape[3]
        if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
            return h, w
        if "imgsz" in meta:
            value = ast.literal_eval(meta["imgsz"]) if meta["imgsz"].strip()[:1] in "[(" else int(meta["imgsz"])
            return (value, value) if isinstance(value, int) else (int(value[0]), int(value[1]))
        return _DEFAULT_IMGSZ, _DEFAULT_IMGSZ

    def _output_shape(self, height: int, width: int) -> tuple[int, ...]:
        outputs = self.session.get_outputs()
        shape = outputs[0].shape
        if all(isinstance(d, int) and d > 0 for d in shape):
            return tuple(shape)
        # Symbolic dimensions: one probe run tells the real shape.
        return self._run(np.zeros((1, 3, height, width), dtype=np.float32)).shape

    def _detect_layout(self, shape, meta, stated, class_names) -> Layout:
        known = len(class_names) if class_names is not None else (
            len(_parse_names(meta["names"]) or []) if "names" in meta else 0)
        choice = stated or meta.get("layout")
        if choice is not None:
            if choice not in LAYOUTS:
                raise InputError(f"unknown layout {choice!r}; choose from {', '.join(LAYOUTS)}", source=self.name)
            if len(shape) != (4 if choice == "fastestdet" else 3):
                raise InputError(f"output shape {tuple(shape)} does not fit layout {choice!r}", source=self.name)
            return choice
        if len(shape) == 4 and shape[1] > 5:
            return "fastestdet"
        if len(shape) == 3:
            _, a, b = shape
            if known:
                if a == 4 + known:
                    return "ultralytics"
                if b == 5 + known:
                    return "yolov5"
            else:
                # Without class names: the class axis is the shorter one, when both could be.
                fits_ultralytics, fits_yolov5 = a >= 5, b >= 6
                if fits_ultralytics and (not fits_yolov5 or a < b):
                    return "ultralytics"
                if fits_yolov5:
                    return "yolov5"
        raise InputError(
            f"output shape {tuple(shape)} matches none of the known layouts (ultralytics (B, 4+C, N), "
            "yolov5 (B, N, 5+C), fastestdet (B, 5+C, H, W)); state one with --layout", source=self.name)

    def _num_classes(self, shape) -> int:
        if self.layout == "ultralytics":
            return shape[1] - 4
        if self.layout == "yolov5":
            return shape[2] - 5
        return shape[1] - 5

    def _run(self, tensor: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: tensor})[0]

    def candidates(self, tensor: np.ndarray, transform: Transform, member: int = 0,
                   name: str | None = None, min_score: float = 0.0) -> MemberDetections:
        """Raw candidates (before NMS) of one pre-processed image, boxes in original pixels.

        Every candidate is validated (NaN, range), then those whose winning class scores below
        ``min_score`` are dropped before the float64 copy: a 640 px YOLO head has 25,200 rows.
        """
        boxes, probs = decode(self._run(tensor)[0], self.layout, self.spec)
        best = validate_member(boxes, probs, name or self.name)
        if min_score > 0.0:
            keep = best >= min_score
            boxes, probs = boxes[keep], probs[keep]
        return MemberDetections.validated(transform.to_original(boxes.astype(np.float64)), probs, member,
                                          name or self.name)

    def __call__(self, image: np.ndarray, member: int = 0) -> MemberDetections:
        tensor, transform = preprocess(image, self.spec)
        return self.candidates(tensor, transform, member)


def member_latency(path: str | Path, repeats: int = 100, threads: int = 1) -> dict:
    """Median ONNX Runtime time of one member's forward pass at its own input size."""
    det = OnnxDetector(path, threads=threads)
    tensor = np.random.default_rng(0).random((1, 3, det.spec.height, det.spec.width), dtype=np.float32)
    ms = median_call_ms(lambda: det.session.run(None, {det.input_name: tensor}), repeats)
    return {"onnx": Path(path).name, "input": [det.spec.height, det.spec.width],
            "size_bytes": Path(path).stat().st_size, "median_ms": round(ms, 3)}

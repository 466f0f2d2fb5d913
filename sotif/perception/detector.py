"""What an ensemble member is: the :class:`Detector` protocol, and the input preparation it names.

Any object with a name, its class names, an :class:`InputSpec` and a ``candidates`` method can be
a member of :class:`~sotif.perception.ensemble.Ensemble`: an ONNX model
(:class:`~sotif.perception.backends.onnx.OnnxDetector`), another runtime, or a wrapper around a
member (fault injection). Members whose specs are equal share one pre-processed tensor per frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import cv2
import numpy as np

from sotif.quantify.types import MemberDetections

Resize = Literal["letterbox", "resize"]
Channels = Literal["rgb", "bgr"]
RESIZES = ("letterbox", "resize")
_LETTERBOX_PAD = 114


@dataclass(frozen=True)
class InputSpec:
    """What a model expects; detectors with equal specs share one pre-processed tensor."""

    height: int
    width: int
    resize: Resize
    channels: Channels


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


@runtime_checkable
class Detector(Protocol):
    """One ensemble member: raw candidates (before NMS) with their full class vectors.

    A class that subclasses this protocol explicitly inherits :meth:`__call__`.
    """

    name: str
    class_names: tuple[str, ...]
    spec: InputSpec

    def candidates(self, tensor: np.ndarray, transform: Transform, member: int = 0,
                   name: str | None = None, min_score: float = 0.0) -> MemberDetections:
        """Candidates of one tensor pre-processed per :attr:`spec`, boxes in original-image pixels,
        validated, and without those whose winning class scores below ``min_score``."""
        ...

    def __call__(self, image: np.ndarray, member: int = 0) -> MemberDetections:
        """Candidates of one BGR uint8 image."""
        tensor, transform = preprocess(image, self.spec)
        return self.candidates(tensor, transform, member)

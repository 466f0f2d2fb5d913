"""What an ensemble member is: the :class:`Detector` protocol, and the input preparation it names.

Any object with a name, its class names, an :class:`InputSpec` and a ``candidates`` method can be
a member of :class:`~sotif.perception.ensemble.Ensemble`: an ONNX model
(:class:`~sotif.perception.backends.onnx.OnnxDetector`), another runtime, or a wrapper around a
member (fault injection). Members whose specs are equal share one pre-processed tensor per frame.
A :class:`TwoPhaseDetector` splits ``candidates`` into its forward pass and the decoding of its
outputs, which the ensemble does on the thread that collects the members.

A spec is the layout's default (:meth:`InputSpec.of_layout`) with what the model's metadata and
the ensemble manifest state laid over it, key by key (:meth:`InputSpec.stated`).
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import cv2
import numpy as np

from sotif.errors import InputError
from sotif.quantify.types import MemberDetections

if TYPE_CHECKING:
    from sotif.perception.layouts import HeadLayout

Resize = Literal["letterbox", "resize"]
Channels = Literal["rgb", "bgr"]
Scale = Literal["unit", "raw"]           # unit: x / 255 into [0, 1]; raw: the 0-255 values as they are
Align = Literal["center", "top-left"]    # where a letterboxed image sits; the rest is padding
RESIZES = ("letterbox", "resize")
CHANNELS = ("rgb", "bgr")
SCALES = ("unit", "raw")
ALIGNS = ("center", "top-left")
_CHOICES = {"resize": RESIZES, "channels": CHANNELS, "scale": SCALES, "align": ALIGNS}
PREPROCESS_KEYS = ("resize", "channels", "scale", "mean", "std", "pad", "align")


@dataclass(frozen=True)
class InputSpec:
    """What a model expects; detectors with equal specs share one pre-processed tensor.

    ``mean`` and ``std`` are per tensor channel (after the colour order is applied) and in the
    units of ``scale``: the tensor is ``(pixels · scale − mean) / std``.
    """

    height: int
    width: int
    resize: Resize
    channels: Channels
    scale: Scale = "unit"
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    pad: int = 114
    align: Align = "center"

    @classmethod
    def of_layout(cls, head: HeadLayout, height: int, width: int) -> InputSpec:
        """The pre-processing ``head``'s models get unless they state otherwise."""
        return cls(height, width, head.resize, head.channels, head.scale, head.mean, head.std, head.pad,
                   head.align)

    def stated(self, values: Mapping[str, object], source: str | None,
               key: Callable[[str], str] = str) -> InputSpec:
        """This spec with ``values`` (:func:`preprocess_settings`) in place of its own."""
        return replace(self, **preprocess_settings(values, source, key))


def preprocess_settings(values: Mapping[str, object], source: str | None,
                        key: Callable[[str], str] = str) -> dict[str, object]:
    """``values`` by :data:`PREPROCESS_KEYS` name, checked and typed (mean and std as 3 floats).

    Values may be typed (a manifest's JSON) or text (ONNX metadata). ``key(name)`` is how the
    source spells a key, so that an :class:`InputError` names the file and the key as written.
    """
    unknown = sorted(set(values) - set(PREPROCESS_KEYS))
    if unknown:
        raise InputError(f"unknown pre-processing key {key(unknown[0])!r} (known: {', '.join(PREPROCESS_KEYS)})",
                         source=source)
    return {name: _parse(name, value, source, key(name)) for name, value in values.items()}


def _parse(name: str, value: object, source: str | None, spelled: str) -> object:
    def bad(expected: str) -> InputError:
        return InputError(f"pre-processing key {spelled!r}: expected {expected}, got {value!r}", source=source)

    if name in _CHOICES:
        if value not in _CHOICES[name]:
            raise bad(" or ".join(repr(choice) for choice in _CHOICES[name]))
        return value
    if isinstance(value, str):   # ONNX metadata holds text: a literal only, never code
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise bad("a number" if name == "pad" else "3 numbers") from None
    if name == "pad":
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
            raise bad("an integer in [0, 255]")
        return value
    numbers = value if isinstance(value, (list, tuple)) else ()
    if len(numbers) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in numbers):
        raise bad("3 numbers")
    triple = tuple(float(v) for v in numbers)
    if not all(np.isfinite(triple)) or (name == "std" and min(triple) <= 0):
        raise bad("3 finite numbers" + (", all > 0" if name == "std" else ""))
    return triple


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
    """BGR uint8 image → (1, 3, H, W) float32 per the spec, and its back-transform."""
    h, w = image.shape[:2]
    if spec.resize == "letterbox":
        r = min(spec.height / h, spec.width / w)
        nw, nh = int(round(w * r)), int(round(h * r))
        resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else image
        if spec.align == "center":
            pad_x, pad_y = (spec.width - nw) / 2, (spec.height - nh) / 2
            top, left = int(round(pad_y - 0.1)), int(round(pad_x - 0.1))
        else:
            top = left = 0
        canvas = np.full((spec.height, spec.width, 3), spec.pad, dtype=np.uint8)
        canvas[top:top + nh, left:left + nw] = resized
        transform = Transform(r, r, left, top, w, h)
    else:
        canvas = cv2.resize(image, (spec.width, spec.height), interpolation=cv2.INTER_LINEAR)
        transform = Transform(spec.width / w, spec.height / h, 0.0, 0.0, w, h)
    if spec.channels == "rgb":
        canvas = canvas[..., ::-1]
    tensor = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32)
    if spec.scale == "unit":
        tensor *= 1.0 / 255.0
    if spec.mean != (0.0, 0.0, 0.0) or spec.std != (1.0, 1.0, 1.0):   # most models: no pass over the tensor
        tensor -= np.array(spec.mean, np.float32)[:, None, None]
        tensor /= np.array(spec.std, np.float32)[:, None, None]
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


@runtime_checkable
class TwoPhaseDetector(Detector, Protocol):
    """A detector whose candidates are :meth:`decode` of :meth:`infer`. An ensemble runs only the
    forward pass on its pool's threads and decodes each member's outputs on the thread that
    collects them: with the decoding on the pool's threads (five members on two cores), the loop's
    frames took 0.33–0.43 ms longer (paired medians of three runs of its 91 frames)."""

    def infer(self, tensor: np.ndarray) -> Sequence[np.ndarray]:
        """The raw outputs of one tensor pre-processed per :attr:`spec`; the part of the work that
        releases the interpreter's lock."""
        ...

    def decode(self, outputs: Sequence[np.ndarray], transform: Transform, member: int = 0,
               name: str | None = None, min_score: float = 0.0) -> MemberDetections:
        """:meth:`candidates` of the tensor whose :meth:`infer` gave ``outputs``."""
        ...

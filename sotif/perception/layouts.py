"""Detector head layouts: how a raw output tensor becomes candidate boxes and eq 3's class vectors.

A layout is one registered unit, a :class:`HeadLayout`: how it is recognised from the output
shape, how many classes that shape carries, how one image's output decodes to boxes (xyxy, input
pixels) each with a full class vector in [0, 1], and the pre-processing its models get unless their
metadata says otherwise. ``--layout``, auto-detection (:func:`resolve_layout`) and the ONNX export
read this registry; a new layout is one :class:`HeadLayout` subclass under :func:`register_layout`.

``ultralytics``  (B, 4+C, N): cx, cy, w, h in input pixels, then C per-class sigmoid
                 probabilities (YOLOv5u/v8/11 exports, and sotif's own built-in members).
``yolov5``       (B, N, 5+C): cx, cy, w, h in input pixels, objectness, C class probabilities;
                 the class vector reported is objectness × class probability, as YOLOv5 scores.
``fastestdet``   (B, 5+C, H, W): one candidate per grid cell: objectness, tanh centre offsets,
                 sigmoid width/height as image fractions, C softmax class scores; the class vector
                 is objectness^0.6 · score^0.4 per class (the authors' ranking, applied per class).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from sotif.errors import InputError

if TYPE_CHECKING:   # annotations only: the CLI reads the layout names without loading OpenCV
    from sotif.perception.detector import Channels, InputSpec, Resize

LAYOUTS: dict[str, HeadLayout] = {}   # by name, in registration order (which breaks ties)


class HeadLayout(ABC):
    """One head layout. Shapes are the model's batched output shape, e.g. ``(1, 84, 8400)``."""

    name: ClassVar[str]
    output: ClassVar[str]                  # the output shape as the README writes it: "(B, 4+C, N)"
    rank: ClassVar[int]                    # dimensions of the output, batch included
    resize: ClassVar[Resize] = "letterbox"
    channels: ClassVar[Channels] = "rgb"

    @abstractmethod
    def num_classes(self, shape: Sequence[int]) -> int:
        """How many class channels an output of this shape carries in this layout."""

    def recognises(self, shape: Sequence[int], known_classes: int) -> bool:
        """Whether an output of ``shape`` reads as this layout; ``known_classes`` is the number of
        class names the model came with (0 when it came with none)."""
        if len(shape) != self.rank:
            return False
        count = self.num_classes(shape)
        return count >= 1 and (not known_classes or count == known_classes)

    @abstractmethod
    def rows(self, output: np.ndarray) -> np.ndarray:
        """One image's output (batch axis removed) as one row per candidate, channels in head order."""

    @abstractmethod
    def decode(self, output: np.ndarray, spec: InputSpec) -> tuple[np.ndarray, np.ndarray]:
        """One image's output → (N, 4) boxes xyxy in input pixels and (N, C) class vectors."""


def register_layout(cls: type[HeadLayout]) -> type[HeadLayout]:
    """Class decorator: make ``cls`` a layout ``--layout``, auto-detection and export know."""
    if not getattr(cls, "name", ""):
        raise ValueError(f"{cls.__name__} has no layout name")
    if cls.name in LAYOUTS:
        raise ValueError(f"layout {cls.name!r} is already registered")
    LAYOUTS[cls.name] = cls()
    return cls


def layout_names() -> tuple[str, ...]:
    return tuple(LAYOUTS)


def get_layout(name: str, source: str | None = None) -> HeadLayout:
    if name not in LAYOUTS:
        raise InputError(f"unknown layout {name!r}; choose from {', '.join(LAYOUTS)}", source=source)
    return LAYOUTS[name]


def resolve_layout(shape: Sequence[int], stated: str | None, known_classes: int,
                   source: str | None = None) -> HeadLayout:
    """The stated layout if any (it must have the output's rank), else the one the shape reads as.

    Where two layouts read the shape, the one with fewer classes wins: a head has more candidates
    than classes, so the class axis is the shorter one. Equal counts go to the first registered.
    """
    shape = tuple(shape)
    if stated is not None:
        layout = get_layout(stated, source)
        if len(shape) != layout.rank:
            raise InputError(f"output shape {shape} does not fit layout {stated!r}", source=source)
    else:
        fitting = [layout for layout in LAYOUTS.values() if layout.recognises(shape, known_classes)]
        if not fitting:
            known = ", ".join(f"{layout.name} {layout.output}" for layout in LAYOUTS.values())
            raise InputError(f"output shape {shape} matches none of the known layouts ({known}); "
                             "state one with --layout", source=source)
        layout = min(fitting, key=lambda candidate: candidate.num_classes(shape))
    if layout.num_classes(shape) < 1:
        raise InputError(f"output shape {shape} leaves no class channels for layout {layout.name!r}",
                         source=source)
    return layout


def cxcywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    half = boxes[:, 2:4] / 2
    return np.concatenate([boxes[:, :2] - half, boxes[:, :2] + half], axis=1)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


@register_layout
class Ultralytics(HeadLayout):
    """Per-class sigmoids, eq 3's class vector as they are."""

    name = "ultralytics"
    output = "(B, 4+C, N)"
    rank = 3

    def num_classes(self, shape):
        return shape[1] - 4

    def rows(self, output):
        return output.T

    def decode(self, output, spec):
        rows = self.rows(output)
        return cxcywh_to_xyxy(rows[:, :4]), rows[:, 4:]


@register_layout
class YoloV5(HeadLayout):
    """Objectness and class probabilities; the class vector is their product, YOLOv5's own score."""

    name = "yolov5"
    output = "(B, N, 5+C)"
    rank = 3

    def num_classes(self, shape):
        return shape[2] - 5

    def rows(self, output):
        return output

    def decode(self, output, spec):
        return cxcywh_to_xyxy(output[:, :4]), output[:, 5:] * output[:, 4:5]


@register_layout
class FastestDet(HeadLayout):
    """A grid of cells; the class vector is objectness^0.6 · score^0.4, its authors' ranking."""

    name = "fastestdet"
    output = "(B, 5+C, H, W)"
    rank = 4
    resize = "resize"
    channels = "bgr"

    def num_classes(self, shape):
        return shape[1] - 5

    def recognises(self, shape, known_classes):
        # The only grid layout: class names that do not fit are reported as such, not as an
        # unknown layout.
        return len(shape) == self.rank and self.num_classes(shape) >= 1

    def rows(self, output):
        return output.reshape(output.shape[0], -1).T

    def decode(self, output, spec):
        _, gh, gw = output.shape
        grid_y, grid_x = np.mgrid[0:gh, 0:gw]
        cells = self.rows(output)
        cx = (np.tanh(cells[:, 1]) + grid_x.ravel()) / gw * spec.width
        cy = (np.tanh(cells[:, 2]) + grid_y.ravel()) / gh * spec.height
        bw = _sigmoid(cells[:, 3]) * spec.width
        bh = _sigmoid(cells[:, 4]) * spec.height
        boxes = cxcywh_to_xyxy(np.stack([cx, cy, bw, bh], axis=1))
        obj = np.clip(cells[:, 0], 0.0, 1.0)[:, None]
        scores = np.clip(cells[:, 5:], 0.0, 1.0)
        return boxes, obj ** 0.6 * scores ** 0.4

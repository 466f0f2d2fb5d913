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
``yolox``        (B, N, 5+C): raw grid outputs of strides 8, 16, 32 (cx, cy offsets from the cell,
                 log w, log h, in strides), objectness, C class probabilities; the class vector is
                 objectness × class probability, as YOLOX scores. Same shape as ``yolov5``: stated,
                 never guessed.
``nanodet``      per stride 8, 16, 32, (B, N_s, C) independent class sigmoids and (B, N_s, 32)
                 logits of the distances from the cell centre to the four sides (8 bins each, the
                 GFL head); the class vector is the sigmoids as they are (there is no objectness).
``picodet``      as ``nanodet``, over strides 8, 16, 32, 64 (PP-PicoDet).

A layout reads a model's outputs as one array: :meth:`HeadLayout.join` (every output of a head
with several, such as the GFL heads, side by side) and recognises it by the shape that gives
(:meth:`HeadLayout.joined_shape`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from sotif.errors import InputError

if TYPE_CHECKING:   # annotations only: the CLI reads the layout names without loading OpenCV
    from sotif.perception.detector import Align, Channels, InputSpec, Resize, Scale

Shape = tuple[int, ...]
LAYOUTS: dict[str, HeadLayout] = {}   # by name, in registration order (which breaks ties)


class HeadLayout(ABC):
    """One head layout. Shapes are the model's batched output shape, e.g. ``(1, 84, 8400)``; for a
    head with several outputs, the shape of their :meth:`join`.

    The class attributes from ``resize`` on are the pre-processing of the layout's models unless
    their metadata or manifest entry says otherwise (:class:`~sotif.perception.detector.InputSpec`).
    """

    name: ClassVar[str]
    output: ClassVar[str]                  # the output shape as the README writes it: "(B, 4+C, N)"
    rank: ClassVar[int]                    # dimensions of the (joined) output, batch included
    resize: ClassVar[Resize] = "letterbox"
    channels: ClassVar[Channels] = "rgb"
    scale: ClassVar[Scale] = "unit"
    mean: ClassVar[tuple[float, float, float]] = (0.0, 0.0, 0.0)
    std: ClassVar[tuple[float, float, float]] = (1.0, 1.0, 1.0)
    pad: ClassVar[int] = 114
    align: ClassVar[Align] = "center"

    def joined_shape(self, shapes: Sequence[Shape]) -> Shape | None:
        """The shape :meth:`join` makes of outputs of ``shapes`` (every output of the model, in
        graph order), or None where this layout takes no such outputs. Here: one output, as is."""
        return tuple(shapes[0]) if len(shapes) == 1 else None

    def join(self, outputs: Sequence[np.ndarray]) -> np.ndarray:
        """Every (batched) output of the model as the one array the other methods read."""
        return outputs[0]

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


def resolve_layout(shapes: Sequence[int] | Sequence[Sequence[int]], stated: str | None, known_classes: int,
                   source: str | None = None) -> HeadLayout:
    """The stated layout if any (it must take outputs of these shapes), else the one they read as.

    ``shapes`` is every output's shape, or the one shape of a model with one output. Where two
    layouts read the shapes, the one with fewer classes wins: a head has more candidates than
    classes, so the class axis is the shorter one. Equal counts go to the first registered.
    """
    shapes = [tuple(shapes)] if shapes and isinstance(shapes[0], (int, np.integer)) else [tuple(s) for s in shapes]
    shown = shapes[0] if len(shapes) == 1 else shapes
    if stated is not None:
        layout = get_layout(stated, source)
        joined = layout.joined_shape(shapes)
        if joined is None or len(joined) != layout.rank:
            raise InputError(f"output shape {shown} does not fit layout {stated!r}", source=source)
    else:
        fitting = [(layout, joined) for layout in LAYOUTS.values()
                   if (joined := layout.joined_shape(shapes)) is not None and layout.recognises(joined, known_classes)]
        if not fitting:
            known = ", ".join(f"{layout.name} {layout.output}" for layout in LAYOUTS.values())
            raise InputError(f"output shape {shown} matches none of the known layouts ({known}); "
                             "state one with --layout", source=source)
        layout, joined = min(fitting, key=lambda candidate: candidate[0].num_classes(candidate[1]))
    if layout.num_classes(joined) < 1:
        raise InputError(f"output shape {shown} leaves no class channels for layout {layout.name!r}",
                         source=source)
    return layout


def cxcywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    half = boxes[:, 2:4] / 2
    return np.concatenate([boxes[:, :2] - half, boxes[:, :2] + half], axis=1)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


@lru_cache(maxsize=32)
def _grid_cells(height: int, width: int, strides: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Every cell of the grids of ``strides`` over an input, in head order (stride by stride, each
    row-major): (N, 2) column and row, and (N, 1) the cell's stride. A grid has ceil(size / stride)
    cells a side, as a stride-2 convolution with padding leaves them. Read-only (cached)."""
    cells, steps = [], []
    for stride in strides:
        rows, cols = np.mgrid[0:-(-height // stride), 0:-(-width // stride)]
        cells.append(np.stack([cols.ravel(), rows.ravel()], axis=1))
        steps.append(np.full(rows.size, stride))
    cell, step = np.concatenate(cells).astype(np.float32), np.concatenate(steps).astype(np.float32)[:, None]
    cell.flags.writeable = step.flags.writeable = False
    return cell, step


def _cells_of(output: np.ndarray, spec: InputSpec, strides: tuple[int, ...], layout: str):
    cell, step = _grid_cells(spec.height, spec.width, strides)
    if len(cell) != len(output):
        raise InputError(f"{len(output)} candidates, but the {layout} grids of strides "
                         f"{', '.join(map(str, strides))} over a {spec.height}x{spec.width} input have {len(cell)}")
    return cell, step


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


@register_layout
class YoloX(HeadLayout):
    """Raw outputs over the grids of strides 8, 16, 32 (eq 3's class vector: objectness × class
    probability, YOLOX's own score). Input as YOLOX's demo: BGR 0-255, letterboxed into the top
    left corner, padded with 114."""

    name = "yolox"
    output = "(B, N, 5+C) raw, strides 8/16/32"
    rank = 3
    channels = "bgr"
    scale = "raw"
    align = "top-left"
    strides: ClassVar[tuple[int, ...]] = (8, 16, 32)

    def num_classes(self, shape):
        return shape[2] - 5

    def recognises(self, shape, known_classes):
        # YOLOv5's shape exactly, and a YOLOX export with its boxes decoded in the graph is a yolov5
        # head: only the values tell raw from decoded, so a raw YOLOX head is stated, never guessed.
        return False

    def rows(self, output):
        return output

    def decode(self, output, spec):
        cell, stride = _cells_of(output, spec, self.strides, self.name)
        centre = (output[:, :2] + cell) * stride
        size = np.exp(output[:, 2:4]) * stride
        return cxcywh_to_xyxy(np.concatenate([centre, size], axis=1)), output[:, 5:] * output[:, 4:5]


class GflHead(HeadLayout):
    """A Generalized Focal Loss head: per stride, (B, N_s, C) class sigmoids and (B, N_s, 4·(R+1))
    logits of a distribution over 0..R of each side's distance from the cell centre, in strides.

    The outputs may come in any order; those of one stride share N_s, and the distribution is the
    one 4·(R+1) channels wide (so a head whose class count is also 4·(R+1) is not recognised: state
    it). Joined, a row is the 4·(R+1) logits then the C probabilities, strides finest first. There
    is no objectness: eq 3's class vector is the sigmoids as they are.
    """

    rank = 3
    reg_max: ClassVar[int] = 7
    strides: ClassVar[tuple[int, ...]]

    @property
    def bins(self) -> int:
        return 4 * (self.reg_max + 1)

    def _pairs(self, shapes: Sequence[Shape]) -> list[tuple[int, int]] | None:
        """(class output, distribution output) per stride, finest first, or None."""
        if len(shapes) != 2 * len(self.strides) or any(len(s) != 3 for s in shapes):
            return None
        by_cells: dict[int, list[int]] = {}
        for index, shape in enumerate(shapes):
            by_cells.setdefault(shape[1], []).append(index)
        if len(by_cells) != len(self.strides) or any(len(pair) != 2 for pair in by_cells.values()):
            return None
        pairs = []
        for cells in sorted(by_cells, reverse=True):
            first, second = by_cells[cells]
            wide = [index for index in (first, second) if shapes[index][2] == self.bins]
            if len(wide) != 1:
                return None
            pairs.append((second if wide[0] == first else first, wide[0]))
        if len({shapes[c][2] for c, _ in pairs}) != 1 or len({s[0] for s in shapes}) != 1:
            return None
        return pairs

    def joined_shape(self, shapes):
        pairs = self._pairs(shapes)
        if pairs is None:
            return None
        return (shapes[0][0], sum(shapes[c][1] for c, _ in pairs), self.bins + shapes[pairs[0][0]][2])

    def join(self, outputs):
        pairs = self._pairs([o.shape for o in outputs])
        return np.concatenate([np.concatenate([outputs[d], outputs[c]], axis=2) for c, d in pairs], axis=1)

    def num_classes(self, shape):
        return shape[2] - self.bins

    def rows(self, output):
        return output

    def decode(self, output, spec):
        cell, stride = _cells_of(output, spec, self.strides, self.name)
        logits = output[:, :self.bins].reshape(len(output), 4, self.reg_max + 1)
        weights = np.exp(logits - logits.max(axis=2, keepdims=True))
        expected = weights @ np.arange(self.reg_max + 1, dtype=np.float32) / weights.sum(axis=2)
        distance = expected * stride                       # left, top, right, bottom in input pixels
        centre = (cell + 0.5) * stride
        return np.concatenate([centre - distance[:, :2], centre + distance[:, 2:]], axis=1), output[:, self.bins:]


@register_layout
class NanoDet(GflHead):
    """NanoDet-m: GFL over strides 8, 16, 32. Input as its demos: BGR 0-255 (mean and std are in
    the graph), letterboxed about the centre, padded with black."""

    name = "nanodet"
    output = "(B, N_s, C) + (B, N_s, 32), s = 8/16/32"
    strides = (8, 16, 32)
    channels = "bgr"
    scale = "raw"
    pad = 0


@register_layout
class PicoDet(GflHead):
    """PP-PicoDet: GFL over strides 8, 16, 32, 64. Input as PaddleDetection's: RGB, x/255 less the
    ImageNet mean over its std, plainly resized."""

    name = "picodet"
    output = "(B, N_s, C) + (B, N_s, 32), s = 8/16/32/64"
    strides = (8, 16, 32, 64)
    resize = "resize"
    mean = (0.485, 0.456, 0.406)
    std = (0.229, 0.224, 0.225)

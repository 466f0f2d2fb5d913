"""Warning accuracy (the paper's Fig. 5, 97.71 %): per frame, should the object have been warned
about, and was it?

One frame counts once: *should warn* is the ground truth (a person's label, or for the closed loop
what the synthetic world knows, :mod:`sotif.runtime.warning`), *warned* is the system's answer (an
object at uncertainty level medium or above, eq 5). :class:`WarningCounts` keeps the confusion
counts both use.

``sotif evaluate video --labels FILE`` scores a user's own labelled frame sequence (a video or an
image folder, frames counted from 0 in the order :class:`~sotif.data.sources.FrameSource` reads
them). The label file is CSV or JSONL, by its suffix:

- ``.csv``: a header ``frame,should_warn`` or ``frame,should_warn,x1,y1,x2,y2``, then one row per
  labelled frame; ``should_warn`` is ``1``/``0``/``true``/``false``; the box (pixels of the frame,
  xyxy) names the object the label is about.
- ``.jsonl``: one object per line, ``{"frame": 12, "should_warn": true, "box": [x1, y1, x2, y2]}``
  (``box`` optional).

With a box, the frame is warned when the ensemble object that best overlaps it (IoU ≥ the match
IoU, 0.5) is at the warned level; an object the ensemble missed is not warned. Without a box, any
object of the frame at that level warns. Levels are per frame (no tracking), as in Fig. 5.
Frames without a label are not scored. A label the file cannot hold (bad number, a frame listed
twice or past the end of the sequence, a box that is not x1 < x2, y1 < y2) stops with the file and
line, exit 2.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sotif.data.sources import FrameSource
from sotif.errors import InputError
from sotif.quantify.nms import box_iou
from sotif.quantify.types import EnsembleObjects

WARNED_LEVELS = {"medium": 1, "high": 2}
_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no")


@dataclass
class WarningCounts:
    """Confusion counts of per-frame warnings: positive = warned."""

    true_positive: int = 0    # should warn, warned
    false_positive: int = 0   # warned without cause
    false_negative: int = 0   # should warn, not warned (the dangerous error)
    true_negative: int = 0

    def add(self, should_warn: bool, warned: bool) -> None:
        if should_warn:
            if warned:
                self.true_positive += 1
            else:
                self.false_negative += 1
        elif warned:
            self.false_positive += 1
        else:
            self.true_negative += 1

    @property
    def frames(self) -> int:
        return self.true_positive + self.false_positive + self.false_negative + self.true_negative

    @property
    def accuracy(self) -> float | None:
        return None if not self.frames else (self.true_positive + self.true_negative) / self.frames

    def record(self) -> dict[str, Any]:
        def ratio(a: int, b: int) -> float | None:
            return round(a / b, 4) if b else None

        return {"accuracy": None if self.accuracy is None else round(self.accuracy, 4), "frames": self.frames,
                "true_positive": self.true_positive, "false_positive": self.false_positive,
                "false_negative": self.false_negative, "true_negative": self.true_negative,
                "recall": ratio(self.true_positive, self.true_positive + self.false_negative),
                "precision": ratio(self.true_positive, self.true_positive + self.false_positive)}


@dataclass(frozen=True)
class FrameLabel:
    frame: int
    should_warn: bool
    box: tuple[float, float, float, float] | None = None
    line: int = 0             # in the label file, for messages


def _flag(text: Any, source: str, line: int) -> bool:
    if isinstance(text, bool):
        return text
    word = str(text).strip().lower()
    if word in _TRUE:
        return True
    if word in _FALSE:
        return False
    raise InputError(f"should_warn must be 1/0/true/false, got {text!r}", source=source, line=line)


def _frame_index(value: Any, source: str, line: int) -> int:
    try:
        index = int(str(value).strip()) if not isinstance(value, (bool, float)) else None
    except ValueError:
        index = None
    if index is None or index < 0:
        raise InputError(f"frame must be an integer >= 0, got {value!r}", source=source, line=line)
    return index


def _box(values: Sequence[Any] | None, source: str, line: int) -> tuple[float, float, float, float] | None:
    if values is None:
        return None
    try:
        box = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        box = ()
    if len(box) != 4 or not all(math.isfinite(v) for v in box) or not (box[0] < box[2] and box[1] < box[3]):
        raise InputError(f"box must be four finite numbers x1 < x2, y1 < y2 (pixels), got {values!r}",
                         source=source, line=line)
    return box  # type: ignore[return-value]


def read_labels(path: str | Path) -> list[FrameLabel]:
    """The labelled frames of a CSV or JSONL label file (see the module doc), in file order."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InputError("label file not found", source=source)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the label file ({exc})", source=source) from None
    suffix = path.suffix.lower()
    labels: list[FrameLabel] = []
    if suffix == ".csv":
        rows = list(csv.reader(text.splitlines()))
        if not rows:
            raise InputError("empty label file (expected a header frame,should_warn[,x1,y1,x2,y2])", source=source)
        header = [h.strip().lower() for h in rows[0]]
        if header not in (["frame", "should_warn"], ["frame", "should_warn", "x1", "y1", "x2", "y2"]):
            raise InputError(f"header must be frame,should_warn or frame,should_warn,x1,y1,x2,y2, got "
                             f"{','.join(rows[0])!r}", source=source, line=1)
        for number, row in enumerate(rows[1:], start=2):
            if not any(cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                raise InputError(f"expected {len(header)} columns, got {len(row)}", source=source, line=number)
            labels.append(FrameLabel(_frame_index(row[0], source, number), _flag(row[1], source, number),
                                     _box(row[2:] if len(row) > 2 else None, source, number), number))
    elif suffix == ".jsonl":
        for number, raw in enumerate(text.splitlines(), start=1):
            if not raw.strip():
                continue
            try:
                item = json.loads(raw)
            except json.JSONDecodeError as exc:
                raise InputError(f"not JSON ({exc.msg})", source=source, line=number) from None
            if not isinstance(item, dict) or "frame" not in item or "should_warn" not in item:
                raise InputError('expected an object with "frame" and "should_warn"', source=source, line=number)
            labels.append(FrameLabel(_frame_index(item["frame"], source, number),
                                     _flag(item["should_warn"], source, number),
                                     _box(item.get("box"), source, number), number))
    else:
        raise InputError(f"label file must be .csv or .jsonl, got {path.suffix!r}", source=source)
    if not labels:
        raise InputError("the label file labels no frame", source=source)
    seen: dict[int, int] = {}
    for label in labels:
        if label.frame in seen:
            raise InputError(f"frame {label.frame} is labelled twice (first on line {seen[label.frame]})",
                             source=source, line=label.line)
        seen[label.frame] = label.line
    return labels


def frame_warned(objects: EnsembleObjects, box: Sequence[float] | None, warned_level: int = 1,
                 iou_threshold: float = 0.5) -> bool:
    """Whether a frame's ensemble objects warn about the labelled object (``box``), or about
    anything when no box is given (see the module doc)."""
    if not len(objects.boxes):
        return False
    levels = np.asarray(objects.level)
    if box is None:
        return bool((levels >= warned_level).any())
    iou = box_iou(np.array([box]), objects.boxes)[0]
    best = int(np.argmax(iou))
    return bool(iou[best] >= iou_threshold and levels[best] >= warned_level)


def evaluate_video(ensemble, source, labels_path: str | Path, *, warn: str = "medium",
                   iou_threshold: float = 0.5) -> dict[str, Any]:
    """Run ``ensemble`` over the labelled frames of ``source`` (a video or image folder) and score
    its per-frame warnings against the labels of ``labels_path``."""
    labels = read_labels(labels_path)
    by_frame = {label.frame: label for label in labels}
    frames = FrameSource(source)
    counts = WarningCounts()
    rows: list[dict[str, Any]] = []
    last = -1
    for frame in frames:
        last = frame.index
        label = by_frame.get(frame.index)
        if label is None:
            continue
        if frame.image is None:
            raise InputError(f"labelled frame {frame.index} cannot be read ({frame.error})", source=frame.source)
        if label.box is not None:
            h, w = frame.image.shape[:2]
            if label.box[2] <= 0 or label.box[3] <= 0 or label.box[0] >= w or label.box[1] >= h:
                raise InputError(f"box {list(label.box)} lies outside the {w}x{h} frame",
                                 source=str(labels_path), line=label.line)
        warned = frame_warned(ensemble(frame.image), label.box, WARNED_LEVELS[warn], iou_threshold)
        counts.add(label.should_warn, warned)
        rows.append({"frame": frame.index, "should_warn": label.should_warn, "warned": warned})
    beyond = [label for label in labels if label.frame > last]
    if beyond:
        raise InputError(f"frame {beyond[0].frame} is past the end of {source} ({last + 1} frames)",
                         source=str(labels_path), line=beyond[0].line)
    return {"source": str(source), "labels": str(labels_path), "warned_level": warn,
            "warning_accuracy": counts.record(), "frames": rows}

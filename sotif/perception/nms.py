"""Per-member non-maximum suppression that keeps each kept box's full class vector."""

from __future__ import annotations

import numpy as np

from sotif.perception.types import MemberDetections

# Rows of the IoU matrix computed at once; bounds memory at raw-head candidate counts (~25k).
_IOU_BLOCK_ROWS = 512


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes, ``(len(a), len(b))``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0.0, None)
    inter = wh[..., 0] * wh[..., 1]
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms_indices(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.45,
                labels: np.ndarray | None = None, max_det: int = 300) -> np.ndarray:
    """Greedy NMS; returns the kept indices by descending score.

    With ``labels`` the suppression is class-aware: boxes of different labels never suppress
    each other (done by shifting each label's boxes to a disjoint region, as batched NMS does).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    n = boxes.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    sorted_boxes = boxes[order]
    if labels is not None:
        span = float(np.abs(sorted_boxes).max()) * 2.0 + 1.0
        sorted_boxes = sorted_boxes + (np.asarray(labels)[order] * span)[:, None]
    # Neighbour lists of "later box overlaps earlier box too much", then one cheap greedy pass:
    # the vectorised part is O(N²/block) and the Python part touches only overlapping pairs.
    later_overlaps: list[np.ndarray] = []
    for start in range(0, n, _IOU_BLOCK_ROWS):
        rows = sorted_boxes[start:start + _IOU_BLOCK_ROWS]
        over = box_iou(rows, sorted_boxes) > iou_threshold
        for r in range(over.shape[0]):
            i = start + r
            later_overlaps.append(np.flatnonzero(over[r, i + 1:]) + i + 1)
    suppressed = np.zeros(n, dtype=bool)
    kept: list[int] = []
    for i in range(n):
        if suppressed[i]:
            continue
        kept.append(i)
        if len(kept) >= max_det:
            break
        suppressed[later_overlaps[i]] = True
    return order[np.asarray(kept, dtype=np.int64)]


def nms(detections: MemberDetections, iou_threshold: float = 0.45, conf_threshold: float = 0.25,
        agnostic: bool = False, max_det: int = 300) -> MemberDetections:
    """NMS on one member's candidates, keeping the whole class vector of each kept box.

    Candidates below ``conf_threshold`` (on their winning class) are dropped first. Class-aware by
    default; ``agnostic=True`` lets any box suppress any other.
    """
    if len(detections) == 0:
        return detections
    scores = detections.scores
    candidates = np.flatnonzero(scores >= conf_threshold)
    if candidates.size == 0:
        return detections.select(candidates)
    labels = None if agnostic else detections.labels[candidates]
    keep = nms_indices(detections.boxes[candidates], scores[candidates], iou_threshold, labels, max_det)
    return detections.select(candidates[keep])

"""Per-member non-maximum suppression that keeps each kept box's full class vector."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sotif.quantify.types import MemberDetections


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes, ``(len(a), len(b))``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ax1, ay1, ax2, ay2 = (a[:, i:i + 1] for i in range(4))
    bx1, by1, bx2, by2 = b.T
    iw = np.minimum(ax2, bx2) - np.maximum(ax1, bx1)
    ih = np.minimum(ay2, by2) - np.maximum(ay1, by1)
    np.maximum(iw, 0.0, out=iw)
    np.maximum(ih, 0.0, out=ih)
    inter = iw * ih
    union = (ax2 - ax1) * (ay2 - ay1) + ((bx2 - bx1) * (by2 - by1)) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = inter / union
    iou[~(union > 0)] = 0.0
    return iou


def _x_overlapping_pairs(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs (i, j), i != j unordered, whose boxes overlap on the x axis.

    A sweep over boxes sorted by x1 finds them without an N × N matrix; detections of distinct
    objects rarely share x-ranges, so this is far smaller than N²/2.
    """
    n = boxes.shape[0]
    order = np.argsort(boxes[:, 0], kind="stable")
    x1 = boxes[order, 0]
    ends = np.searchsorted(x1, boxes[order, 2], side="left")
    starts = np.arange(1, n + 1)
    counts = np.maximum(ends - starts, 0)
    total = int(counts.sum())
    first = np.repeat(np.arange(n), counts)
    offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    second = np.repeat(starts, counts) + offsets
    return order[first], order[second]


def _pair_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.maximum(iw, 0.0) * np.maximum(ih, 0.0)
    union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return inter / np.maximum(union, 1e-12)


def nms_indices(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.45,
                labels: np.ndarray | None = None, max_det: int | None = 300) -> np.ndarray:
    """Greedy NMS; returns the kept indices by descending score (at most ``max_det``).

    With ``labels`` (any integer groups) the suppression is per group: boxes of different groups
    never suppress each other.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    n = boxes.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    sweep = boxes
    if labels is not None:
        # Shift each label's boxes to its own x-range: the sweep then pairs only same-label boxes.
        span = float(boxes[:, 2].max() - boxes[:, 0].min()) + 1.0
        sweep = boxes + (np.asarray(labels) * span)[:, None] * np.array([1.0, 0.0, 1.0, 0.0])
    i, j = _x_overlapping_pairs(sweep)
    over = _pair_iou(boxes[i], boxes[j]) > iou_threshold
    ri, rj = rank[i[over]], rank[j[over]]
    stronger, weaker = np.minimum(ri, rj), np.maximum(ri, rj)
    by_stronger = np.argsort(stronger, kind="stable")
    # Pairs in order of their stronger box: when a box's pairs come up, every box that could
    # suppress it has already been decided, which is exactly greedy NMS.
    suppressed = bytearray(n)
    for s, w in zip(stronger[by_stronger].tolist(), weaker[by_stronger].tolist()):
        if not suppressed[s]:
            suppressed[w] = 1
    kept_ranks = np.flatnonzero(np.frombuffer(bytes(suppressed), dtype=np.uint8) == 0)[:max_det]
    return order[kept_ranks]


def nms(detections: MemberDetections, iou_threshold: float = 0.45, conf_threshold: float = 0.25,
        agnostic: bool = False, max_det: int = 300) -> MemberDetections:
    """NMS on one member's candidates, keeping the whole class vector of each kept box.

    Candidates below ``conf_threshold`` (on their winning class) are dropped first. Class-aware by
    default; ``agnostic=True`` lets any box suppress any other.
    """
    return nms_members([detections], iou_threshold, conf_threshold, agnostic, max_det)[0]


def nms_members(members: Sequence[MemberDetections], iou_threshold: float = 0.45, conf_threshold: float = 0.25,
                agnostic: bool = False, max_det: int = 300) -> list[MemberDetections]:
    """:func:`nms` for every member at once: one vectorised pass in which boxes of different
    members (and, class-aware, of different labels) never suppress each other."""
    sizes = [len(m) for m in members]
    if sum(sizes) == 0:
        return list(members)
    owner = np.repeat(np.arange(len(members)), sizes)
    boxes = np.concatenate([m.boxes for m in members if len(m)])
    probs = np.concatenate([m.probs for m in members if len(m)])
    scores = probs.max(axis=1)
    candidates = np.flatnonzero(scores >= conf_threshold)
    group = owner[candidates]
    if not agnostic:
        group = group * probs.shape[1] + probs[candidates].argmax(axis=1)
    kept = candidates[nms_indices(boxes[candidates], scores[candidates], iou_threshold, group, max_det=None)]
    starts = np.cumsum([0] + sizes[:-1])
    out = []
    for t, m in enumerate(members):
        mine = kept[owner[kept] == t][:max_det]     # still by descending score
        out.append(m.select(mine - starts[t]))
    return out

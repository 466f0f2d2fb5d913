"""Per-member non-maximum suppression that keeps each kept box's full class vector."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sotif.quantify.types import MemberDetections


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes, ``(len(a), len(b))``; 0 where the union is empty."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    wh = np.minimum(a[:, None, 2:], b[None, :, 2:]) - np.maximum(a[:, None, :2], b[None, :, :2])
    np.maximum(wh, 0.0, out=wh)
    inter = wh[..., 0] * wh[..., 1]
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _candidate_pairs(boxes: np.ndarray, iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), unordered, that can overlap by more than ``iou_threshold``.

    A sweep over boxes sorted by x1 finds them without an N × N matrix: IoU > t needs the
    intersection wider than t times either box, so a box j starting right of box i pairs with it
    only if x1_j < x2_i − t·w_i. Detections of distinct objects rarely share x-ranges, so this is
    far smaller than N²/2.
    """
    n = boxes.shape[0]
    order = np.argsort(boxes[:, 0], kind="stable")
    x1 = boxes[order, 0]
    x2 = boxes[order, 2]
    reach = x2 - max(iou_threshold, 0.0) * (x2 - x1)
    ends = np.searchsorted(x1, reach, side="left")
    starts = np.arange(1, n + 1)
    counts = np.maximum(ends - starts, 0)
    total = int(counts.sum())
    first = np.repeat(np.arange(n), counts)
    offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    second = np.repeat(starts, counts) + offsets
    return order[first], order[second]


def _pair_iou(columns: tuple[np.ndarray, ...], area: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    x1, y1, x2, y2 = columns
    iw = np.minimum(x2[i], x2[j]) - np.maximum(x1[i], x1[j])
    ih = np.minimum(y2[i], y2[j]) - np.maximum(y1[i], y1[j])
    inter = np.maximum(iw, 0.0) * np.maximum(ih, 0.0)
    return inter / np.maximum(area[i] + area[j] - inter, 1e-12)


_LAYERS = 8   # array passes of the greedy resolution before the rest goes pair by pair


def _greedy_suppressed(n: int, stronger: np.ndarray, weaker: np.ndarray) -> np.ndarray:
    """Greedy NMS over boxes 0..n-1 ranked by score (0 strongest), given every over-threshold pair
    as (stronger rank, weaker rank): which boxes are suppressed.

    Resolved in layers: an undecided box none of whose stronger partners is kept or undecided is
    kept, and a box with a kept stronger partner is suppressed; each pass settles at least the
    strongest undecided box, and duplicates of one object settle in one or two. What is left after
    :data:`_LAYERS` passes (long chains of partly overlapping boxes) goes pair by pair in order of
    the stronger box, where every box that could suppress a box has been decided before its pairs
    come up: exactly greedy NMS either way.
    """
    status = np.zeros(n, dtype=np.int8)          # 0 undecided, 1 kept, -1 suppressed
    s, w = stronger, weaker
    for _ in range(_LAYERS):
        if s.size == 0:
            break
        blocked = np.zeros(n, dtype=bool)
        blocked[w[status[s] >= 0]] = True
        status[(status == 0) & ~blocked] = 1
        hit = w[status[s] == 1]
        status[hit] = -1                          # a kept box is never a weaker partner of a kept one
        live = (status[w] == 0) & (status[s] >= 0)
        s, w = s[live], w[live]
    if s.size:
        by_stronger = np.argsort(s, kind="stable")
        suppressed = bytearray((status < 0).astype(np.uint8).tobytes())
        for a, b in zip(s[by_stronger].tolist(), w[by_stronger].tolist()):
            if not suppressed[a]:
                suppressed[b] = 1
        return np.frombuffer(bytes(suppressed), dtype=np.uint8) == 1
    return status < 0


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
    i, j = _candidate_pairs(sweep, iou_threshold)
    columns = tuple(np.ascontiguousarray(boxes[:, k]) for k in range(4))
    area = (columns[2] - columns[0]) * (columns[3] - columns[1])
    over = _pair_iou(columns, area, i, j) > iou_threshold
    ri, rj = rank[i[over]], rank[j[over]]
    suppressed = _greedy_suppressed(n, np.minimum(ri, rj), np.maximum(ri, rj))
    return order[np.flatnonzero(~suppressed)[:max_det]]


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

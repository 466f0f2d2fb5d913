"""BSAS with intra-sample exclusivity (Algorithm 1) and the ensemble objects it yields."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Literal

import numpy as np

from sotif.errors import InputError
from sotif.quantify.entropy import (
    DEFAULT_PENALTY,
    DEFAULT_THRESHOLDS,
    penalized_entropy,
    sotif_entropy,
    uncertainty_level,
)
from sotif.quantify.nms import box_iou
from sotif.quantify.scores import DEFAULT_SCORE, LogisticScore, learned_features, risk_score
from sotif.quantify.types import EnsembleObjects, MemberDetections

DEFAULT_AFFINITY = 0.95

Representative = Literal["mean", "seed"]
Assignment = Literal["first", "best"]


def bsas_excl(members: Sequence[MemberDetections], affinity_threshold: float = DEFAULT_AFFINITY,
              representative: Representative = "mean", assignment: Assignment = "first") -> np.ndarray:
    """Algorithm 1: cluster the T members' boxes; returns ``(K, T)`` member-row indices (-1 = none).

    Clusters are seeded from member 1; members 2..T follow in turn, each box (by descending
    confidence) joining a cluster only if its IoU with the cluster's representative is
    ≥ ``affinity_threshold``, its winning label equals the cluster's, and the cluster holds no box
    of this member yet (intra-sample exclusivity). A box that joins nothing starts a new cluster.

    ``representative="mean"`` compares with the running mean box of the cluster (classic BSAS);
    ``"seed"`` with the box that created it. ``assignment="first"`` takes the first eligible cluster
    in creation order (the printed loop); ``"best"`` the one with the highest IoU.
    """
    if representative not in ("mean", "seed"):
        raise ValueError(f"representative must be 'mean' or 'seed', got {representative!r}")
    if assignment not in ("first", "best"):
        raise ValueError(f"assignment must be 'first' or 'best', got {assignment!r}")
    if not 0.0 <= affinity_threshold <= 1.0:
        raise ValueError(f"affinity threshold must lie in [0, 1], got {affinity_threshold}")
    num_members = len(members)
    capacity = sum(len(m) for m in members)
    index = np.full((capacity, num_members), -1, dtype=np.int64)
    box_sum = np.zeros((capacity, 4))   # running sums give the mean representative cheaply
    count = np.zeros(capacity)
    rep = np.zeros((capacity, 4))
    rep_label = np.zeros(capacity, dtype=np.int64)
    n = 0                               # clusters so far
    for t, member in enumerate(members):
        if len(member) == 0:
            continue
        probs = member.probs
        order = np.argsort(-probs.max(axis=1), kind="stable")
        boxes = member.boxes[order]
        labels = probs[order].argmax(axis=1)
        joined = np.full(len(order), -1, dtype=np.int64)
        if n:
            iou = box_iou(boxes, rep[:n])
            eligible = (iou >= affinity_threshold) & (labels[:, None] == rep_label[None, :n])
            rows, cols = np.nonzero(eligible)          # row-major: by box, then creation order
            if assignment == "best" and rows.size:
                by_affinity = np.lexsort((-iou[rows, cols], rows))
                rows, cols = rows[by_affinity], cols[by_affinity]
            taken: set[int] = set()
            for j, k in zip(rows.tolist(), cols.tolist()):
                if joined[j] < 0 and k not in taken:
                    joined[j] = k
                    taken.add(k)
        hit = joined >= 0
        if hit.any():
            k = joined[hit]             # distinct clusters: exclusivity makes plain += safe
            index[k, t] = order[hit]
            box_sum[k] += boxes[hit]
            count[k] += 1.0
            if representative == "mean":
                rep[k] = box_sum[k] / count[k, None]
        new = np.flatnonzero(~hit)
        span = slice(n, n + new.size)
        index[span, t] = order[new]
        box_sum[span] = rep[span] = boxes[new]
        count[span] = 1.0
        rep_label[span] = labels[new]
        n += new.size
    return index[:n]


def check_members(members: Sequence[MemberDetections]) -> int:
    """The common class count of the members; a clear error naming the member that differs."""
    if not members:
        raise InputError("an ensemble needs at least one member")
    num_classes = members[0].num_classes
    for t, m in enumerate(members):
        if m.num_classes != num_classes:
            name = m.name or f"member {t}"
            raise InputError(
                f"has {m.num_classes} classes but member 0 has {num_classes}; "
                "all members must report the same classes (use a class map)",
                source=name,
            )
    return num_classes


def merge_members(members: Sequence[MemberDetections], *,
                  affinity_threshold: float = DEFAULT_AFFINITY,
                  penalty: float = DEFAULT_PENALTY,
                  thresholds: tuple[float, float] = DEFAULT_THRESHOLDS,
                  representative: Representative = "mean",
                  assignment: Assignment = "first",
                  class_names: Sequence[str] = (),
                  score: str = DEFAULT_SCORE,
                  learned: LogisticScore | None = None) -> EnsembleObjects:
    """T members' (post-NMS) detections → ensemble objects with SOTIF entropy.

    Each cluster becomes one object: the mean box and per-coordinate standard deviation of its
    boxes, the mean class vector over the members that detected it (eq 2), E_pe (eq 3), E* (eq 4),
    the mean of the detecting members' own E_pe (for the ``epistemic`` score), the ``learned``
    score when a fitted model is given, and the level (eq 5) of the selected ``score`` under
    ``thresholds`` (that score's scale).
    """
    spec = risk_score(score)
    try:
        spec.validate_thresholds(thresholds)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if spec.fitted and learned is None:
        raise InputError(f"the {score} score needs a fitted model (sotif evaluate calibrate --fit-score)")
    num_classes = check_members(members)
    num_members = len(members)
    index = bsas_excl(members, affinity_threshold, representative, assignment)
    if index.shape[0] == 0:
        return EnsembleObjects.empty(num_classes, num_members, class_names, score)
    present = index >= 0
    detected = present.sum(axis=1)
    offsets = np.cumsum([0] + [len(m) for m in members[:-1]])
    # Row-major order groups each object's member boxes together, so reduceat sums per object.
    rows = (index + offsets[None, :])[present]
    owner = np.nonzero(present)[0]
    starts = np.cumsum(detected) - detected
    boxes = np.concatenate([m.boxes for m in members])[rows]
    probs = np.concatenate([m.probs for m in members])[rows]
    mean_box = np.add.reduceat(boxes, starts, axis=0) / detected[:, None]
    box_std = np.sqrt(np.add.reduceat((boxes - mean_box[owner]) ** 2, starts, axis=0) / detected[:, None])
    mean_probs = np.add.reduceat(probs, starts, axis=0) / detected[:, None]
    entropy = sotif_entropy(mean_probs)
    member_entropy = np.add.reduceat(np.atleast_1d(sotif_entropy(probs)), starts) / detected
    penalised = penalized_entropy(entropy, detected, num_members, penalty)
    objects = EnsembleObjects(mean_box, box_std, mean_probs, detected.astype(np.int64), num_members,
                              np.atleast_1d(entropy), np.atleast_1d(penalised), np.zeros(len(detected), np.int64),
                              index, tuple(class_names), member_entropy, score=score)
    if learned is not None:
        objects = replace(objects, score_values={"learned": learned(learned_features(objects))})
    return replace(objects, level=np.atleast_1d(uncertainty_level(objects.risk, thresholds)))

"""BSAS with intra-sample exclusivity (Algorithm 1) and the ensemble objects it yields."""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

from sotif.errors import InputError
from sotif.perception.entropy import (
    DEFAULT_PENALTY, DEFAULT_THRESHOLDS, penalized_entropy, sotif_entropy, uncertainty_level,
)
from sotif.perception.nms import box_iou
from sotif.perception.types import EnsembleObjects, MemberDetections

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
    rows: list[list[int]] = []          # per cluster: member-row index per member
    box_sum = np.zeros((0, 4))          # per cluster: sum of member boxes (for the running mean)
    count = np.zeros(0)
    rep = np.zeros((0, 4))
    rep_label = np.zeros(0, dtype=np.int64)
    for t, member in enumerate(members):
        if len(member) == 0:
            continue
        order = np.argsort(-member.scores, kind="stable")
        boxes = member.boxes[order]
        labels = member.labels[order]
        n_clusters = len(rows)
        joined = np.full(len(order), -1, dtype=np.int64)
        if n_clusters:
            iou = box_iou(boxes, rep)
            eligible = (iou >= affinity_threshold) & (labels[:, None] == rep_label[None, :])
            taken = np.zeros(n_clusters, dtype=bool)
            for j in np.flatnonzero(eligible.any(axis=1)):
                candidates = np.flatnonzero(eligible[j] & ~taken)
                if candidates.size == 0:
                    continue
                k = candidates[0] if assignment == "first" else candidates[np.argmax(iou[j, candidates])]
                taken[k] = True
                joined[j] = k
        for j, k in enumerate(joined):
            if k >= 0:
                rows[k][t] = int(order[j])
        new = np.flatnonzero(joined < 0)
        for j in new:
            r = [-1] * num_members
            r[t] = int(order[j])
            rows.append(r)
        hit = joined >= 0
        if hit.any():
            np.add.at(box_sum, joined[hit], boxes[hit])
            np.add.at(count, joined[hit], 1.0)
        box_sum = np.concatenate([box_sum, boxes[new]])
        count = np.concatenate([count, np.ones(new.size)])
        rep_label = np.concatenate([rep_label, labels[new]])
        rep = box_sum / count[:, None] if representative == "mean" else np.concatenate([rep, boxes[new]])
    if not rows:
        return np.zeros((0, num_members), dtype=np.int64)
    return np.asarray(rows, dtype=np.int64)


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
                  class_names: Sequence[str] = ()) -> EnsembleObjects:
    """T members' (post-NMS) detections → ensemble objects with SOTIF entropy.

    Each cluster becomes one object: the mean box and per-coordinate standard deviation of its
    boxes, the mean class vector over the members that detected it (eq 2), E_pe (eq 3), E* (eq 4)
    and the level (eq 5).
    """
    num_classes = check_members(members)
    num_members = len(members)
    index = bsas_excl(members, affinity_threshold, representative, assignment)
    k = index.shape[0]
    if k == 0:
        return EnsembleObjects.empty(num_classes, num_members, class_names)
    box_stack = np.zeros((k, num_members, 4))
    prob_stack = np.zeros((k, num_members, num_classes))
    present = index >= 0
    for t, member in enumerate(members):
        rows = index[:, t]
        hit = rows >= 0
        if hit.any():
            box_stack[hit, t] = member.boxes[rows[hit]]
            prob_stack[hit, t] = member.probs[rows[hit]]
    detected = present.sum(axis=1)
    weight = present[..., None] / detected[:, None, None]
    mean_box = (box_stack * weight).sum(axis=1)
    box_std = np.sqrt((((box_stack - mean_box[:, None, :]) ** 2) * weight).sum(axis=1))
    mean_probs = (prob_stack * weight).sum(axis=1)
    entropy = sotif_entropy(mean_probs)
    penalised = penalized_entropy(entropy, detected, num_members, penalty)
    level = uncertainty_level(penalised, thresholds)
    return EnsembleObjects(mean_box, box_std, mean_probs, detected.astype(np.int64), num_members,
                           np.atleast_1d(entropy), np.atleast_1d(penalised), np.atleast_1d(level),
                           index, tuple(class_names))

"""The PeSOTIF protocol: matching results to ground truth, the sets E/H, A/I, U/C and the indicators.

Every *result* is either an ensemble object or a ground-truth object no object matched (a miss).
Each result is sorted along three dimensions (see ``../shared/paper/pesotif-protocol.md``):

* difficulty: **H** if it is (matched to) a key object, else **E**;
* classification: **A** if it matched a ground-truth object of its own class, else **I**
  (misclassified, ghost, miss);
* uncertainty: **U** if its penalized entropy E* reaches the warning threshold, else **C**.

The results are columnar (:class:`Results`) so that a threshold sweep is a sort and a few
``searchsorted`` calls, not a loop over thresholds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.stats import rankdata

from sotif.quantify.entropy import uncertainty_level, validate_thresholds
from sotif.quantify.nms import box_iou

WarnLevel = Literal["medium", "high"]
MissPolicy = Literal["inaccurate", "ignore"]

# Outcome of a result, in the order of the report's tables.
CORRECT, MISCLASSIFIED, GHOST, MISS = 0, 1, 2, 3
OUTCOME_NAMES = ("correct", "misclassified", "ghost", "miss")

# The eight cells of A/I x U/C x E/H; every set and indicator is a sum of cells.
CELLS = ("A_U_E", "A_U_H", "A_C_E", "A_C_H", "I_U_E", "I_U_H", "I_C_E", "I_C_H")
INDICATORS = ("ACR", "FAR", "CQS", "UQS")


@dataclass(frozen=True)
class MatchRule:
    """How results are formed and which of them count as warned (see docs/fidelity.md)."""

    iou_threshold: float = 0.5
    warn: WarnLevel = "medium"
    misses: MissPolicy = "inaccurate"

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError(f"IoU threshold must lie in (0, 1], got {self.iou_threshold}")
        if self.warn not in ("medium", "high"):
            raise ValueError(f"warned level must be 'medium' or 'high', got {self.warn!r}")
        if self.misses not in ("inaccurate", "ignore"):
            raise ValueError(f"misses must be 'inaccurate' or 'ignore', got {self.misses!r}")

    def warn_threshold(self, thresholds: tuple[float, float]) -> float:
        """The E* from which a result is warned: θ_lm (medium and high) or θ_mh (high only)."""
        low_medium, medium_high = validate_thresholds(thresholds)
        return low_medium if self.warn == "medium" else medium_high

    def to_json(self) -> dict:
        return {
            "iou_threshold": self.iou_threshold,
            "matching": "greedy by descending confidence; each object takes the unmatched ground-truth "
                        "object of its own class with the highest IoU >= threshold, else the unmatched "
                        "one of any class with the highest IoU >= threshold",
            "accurate": "matched and the object's label equals the ground-truth label",
            "warned_levels": ["medium", "high"] if self.warn == "medium" else ["high"],
            "misses": "inaccurate, certain, difficulty of the missed object" if self.misses == "inaccurate"
                      else "not counted",
            "ghosts": "inaccurate, easy (no annotator flagged them)",
        }


def match_frame(gt_boxes: np.ndarray, gt_labels: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                confidence: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """Ground-truth row matched by each object, or -1 (ghost).

    Objects are visited by descending confidence (ties keep their order); each takes the unmatched
    ground-truth object with the highest IoU ≥ ``iou_threshold`` among those of its own class, and
    only if there is none, among those of any class. Preferring the own class keeps a correct
    object from losing its match to an overlapping object of another class; falling back to any
    class is what turns a misclassification into an inaccurate result rather than a ghost plus a miss.
    """
    n = len(labels)
    match = np.full(n, -1, dtype=np.int64)
    if n == 0 or len(gt_labels) == 0:
        return match
    iou = box_iou(boxes, gt_boxes)
    iou[iou < iou_threshold] = -1.0
    same = np.asarray(labels)[:, None] == np.asarray(gt_labels)[None, :]
    taken = np.zeros(len(gt_labels), dtype=bool)
    for i in np.argsort(-np.asarray(confidence), kind="stable"):
        row = np.where(taken, -1.0, iou[i])
        own = np.where(same[i], row, -1.0)
        j = int(own.argmax()) if own.max() >= 0.0 else int(row.argmax())
        if row[j] >= 0.0:
            match[i] = j
            taken[j] = True
    return match


@dataclass(frozen=True)
class Results:
    """One row per result over a whole evaluation.

    ``obj`` is the object's row in its frame's predictions (-1 for a miss), ``gt`` the matched
    ground-truth row (-1 for a ghost); ``score`` is E* (-inf for a miss: never warned).
    """

    frame: np.ndarray
    obj: np.ndarray
    gt: np.ndarray
    outcome: np.ndarray
    hard: np.ndarray
    score: np.ndarray
    label: np.ndarray       # the object's label (-1 for a miss)
    gt_label: np.ndarray    # the ground-truth label (-1 for a ghost)
    confidence: np.ndarray  # the object's confidence (0 for a miss)

    def __len__(self) -> int:
        return self.frame.shape[0]

    @property
    def accurate(self) -> np.ndarray:
        return self.outcome == CORRECT

    @property
    def scored(self) -> np.ndarray:
        """Results that carry an entropy (every result but the misses)."""
        return self.outcome != MISS

    def select(self, mask: np.ndarray) -> Results:
        return Results(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    def levels(self, thresholds: tuple[float, float]) -> np.ndarray:
        """Eq 5 level of each result under ``thresholds`` (-1 for a miss)."""
        return np.where(self.scored, uncertainty_level(np.where(self.scored, self.score, 0.0), thresholds), -1)

    @classmethod
    def concatenate(cls, parts: Sequence[Results]) -> Results:
        if not parts:
            ints = np.zeros(0, dtype=np.int64)
            return cls(ints, ints, ints, ints, np.zeros(0, dtype=bool), np.zeros(0), ints, ints, np.zeros(0))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__))


def frame_results(frame: int, gt_boxes: np.ndarray, gt_labels: np.ndarray, gt_key: np.ndarray,
                  boxes: np.ndarray, labels: np.ndarray, confidence: np.ndarray, score: np.ndarray,
                  rule: MatchRule) -> Results:
    """The results of one frame: its objects (matched or ghosts), then its misses."""
    gt_labels = np.asarray(gt_labels, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    gt_key = np.asarray(gt_key, dtype=bool)
    match = match_frame(gt_boxes, gt_labels, boxes, labels, confidence, rule.iou_threshold)
    matched = match >= 0
    gt_label = np.where(matched, gt_labels[np.maximum(match, 0)] if len(gt_labels) else -1, -1)
    outcome = np.where(~matched, GHOST, np.where(gt_label == labels, CORRECT, MISCLASSIFIED))
    hard = np.where(matched, gt_key[np.maximum(match, 0)] if len(gt_key) else False, False)
    missed = np.setdiff1d(np.arange(len(gt_labels)), match[matched])
    if rule.misses == "ignore":
        missed = missed[:0]
    n, m = len(labels), len(missed)
    return Results(
        frame=np.full(n + m, frame, dtype=np.int64),
        obj=np.concatenate([np.arange(n), np.full(m, -1)]).astype(np.int64),
        gt=np.concatenate([match, missed]).astype(np.int64),
        outcome=np.concatenate([outcome, np.full(m, MISS)]).astype(np.int64),
        hard=np.concatenate([hard, gt_key[missed]]).astype(bool),
        score=np.concatenate([np.asarray(score, dtype=np.float64), np.full(m, -np.inf)]),
        label=np.concatenate([labels, np.full(m, -1)]).astype(np.int64),
        gt_label=np.concatenate([gt_label, gt_labels[missed]]).astype(np.int64),
        confidence=np.concatenate([np.asarray(confidence, dtype=np.float64), np.zeros(m)]),
    )


# ---------------------------------------------------------------------------------- counting
def sweep_cells(results: Results, warn_thresholds: np.ndarray | Sequence[float]) -> dict[str, np.ndarray]:
    """The eight cell counts for each warning threshold (a result is warned iff E* ≥ threshold)."""
    t = np.asarray(warn_thresholds, dtype=np.float64).reshape(-1)
    accurate, hard = results.accurate, results.hard
    cells: dict[str, np.ndarray] = {}
    for a_name, a_mask in (("A", accurate), ("I", ~accurate)):
        for d_name, d_mask in (("E", ~hard), ("H", hard)):
            scores = np.sort(results.score[a_mask & d_mask])
            warned = scores.size - np.searchsorted(scores, t, side="left")
            cells[f"{a_name}_U_{d_name}"] = warned.astype(np.int64)
            cells[f"{a_name}_C_{d_name}"] = (scores.size - warned).astype(np.int64)
    return {name: cells[name] for name in CELLS}


def count_cells(results: Results, warn_threshold: float) -> dict[str, int]:
    return {k: int(v[0]) for k, v in sweep_cells(results, [warn_threshold]).items()}


def set_sizes(cells: Mapping[str, int]) -> dict[str, int]:
    """Every set and intersection the indicators use, as sums of the cells (for the report)."""
    def total(pattern: str) -> int:
        return int(sum(v for k, v in cells.items()
                       if all(p == "*" or p == q for p, q in zip(pattern.split("_"), k.split("_")))))
    return {
        "A": total("A_*_*"), "I": total("I_*_*"), "U": total("*_U_*"), "C": total("*_C_*"),
        "E": total("*_*_E"), "H": total("*_*_H"),
        "I_and_U": total("I_U_*"), "A_and_C": total("A_C_*"),
        "A_and_U_and_E": total("A_U_E"), "A_and_U_and_H": total("A_U_H"),
    }


def indicator_arrays(cells: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ACR, FAR, CQS, UQS (the PeSOTIF protocol's formulas), NaN where a denominator is zero.

    ACR = |I∩U| / |I|;  FAR = |A∩U∩E| / |U|;  CQS = (|A∩C| + |I∩U| + |A∩U∩H|) / (|I| + |A|);
    UQS = (|I∩U| / |I|) / (|A∩U∩E| / |A|).
    """
    c = {k: np.asarray(v, dtype=np.float64) for k, v in cells.items()}
    i_u = c["I_U_E"] + c["I_U_H"]
    n_i = i_u + c["I_C_E"] + c["I_C_H"]
    a_c = c["A_C_E"] + c["A_C_H"]
    n_a = a_c + c["A_U_E"] + c["A_U_H"]
    n_u = i_u + c["A_U_E"] + c["A_U_H"]
    with np.errstate(divide="ignore", invalid="ignore"):
        acr = np.where(n_i > 0, i_u / n_i, np.nan)
        far = np.where(n_u > 0, c["A_U_E"] / n_u, np.nan)
        cqs = np.where(n_i + n_a > 0, (a_c + i_u + c["A_U_H"]) / (n_i + n_a), np.nan)
        false_alert = np.where(n_a > 0, c["A_U_E"] / n_a, np.nan)
        uqs = np.where(false_alert > 0, acr / false_alert, np.nan)
    return {"ACR": acr, "FAR": far, "CQS": cqs, "UQS": uqs}


def indicators(cells: Mapping[str, int]) -> tuple[dict[str, float | None], dict[str, str]]:
    """The four indicators for one cell count, ``None`` where undefined, and the reason why."""
    values = {k: float(v) for k, v in indicator_arrays(cells).items()}
    sizes = set_sizes(cells)
    reasons: dict[str, str] = {}
    if sizes["I"] == 0:
        reasons["ACR"] = reasons["UQS"] = "no inaccurate results (|I| = 0)"
    if sizes["U"] == 0:
        reasons["FAR"] = "no warned results (|U| = 0)"
    if sizes["I"] + sizes["A"] == 0:
        reasons["CQS"] = "no results (|I| + |A| = 0)"
    if "UQS" not in reasons and sizes["A"] == 0:
        reasons["UQS"] = "no accurate results (|A| = 0)"
    if "UQS" not in reasons and sizes["A_and_U_and_E"] == 0:
        reasons["UQS"] = "no false alerts (|A ∩ U ∩ E| = 0): the ratio is unbounded"
    out = {k: (None if k in reasons else round(v, 6)) for k, v in values.items()}
    return out, reasons


def auroc(positive: Sequence[float] | np.ndarray, negative: Sequence[float] | np.ndarray) -> float | None:
    """P(score of a random positive > score of a random negative), a tie counting one half; None
    when either sample is empty.

    The Mann-Whitney U statistic of the positives over ``n_pos * n_neg``, tied scores ranked by
    their mean rank.
    """
    positive = np.asarray(positive, dtype=np.float64).reshape(-1)
    negative = np.asarray(negative, dtype=np.float64).reshape(-1)
    n_pos, n_neg = positive.size, negative.size
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = rankdata(np.concatenate([positive, negative]))
    return float((ranks[:n_pos].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def entropy_auroc(results: Results) -> tuple[float | None, str | None]:
    """:func:`auroc` of E* for telling inaccurate (positive) from accurate results, and why it is
    undefined when it is; misses carry no E*."""
    scored = results.scored
    score, positive = results.score[scored], ~results.accurate[scored]
    if not positive.any():
        return None, "no inaccurate results with an entropy"
    if positive.all():
        return None, "no accurate results"
    return round(auroc(score[positive], score[~positive]), 6), None


def outcome_counts(results: Results) -> dict[str, int]:
    return {name: int((results.outcome == k).sum()) for k, name in enumerate(OUTCOME_NAMES)}

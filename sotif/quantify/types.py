"""The perception value types: what one member sees, and what the ensemble concludes.

``MemberDetections`` flows out of a detector backend (after NMS); ``EnsembleObjects`` flows out of
BSAS-excl + SOTIF entropy and into tracking, evaluation and rendering. Both are columnar (one row
per box / object) so that the hot path stays vectorised; ``EnsembleObjects.records()`` gives the
per-object view written to ``detections.jsonl``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sotif.errors import InputError
from sotif.quantify.scores import DEFAULT_SCORE, SCORES

LEVEL_NAMES = ("low", "medium", "high")
LEVEL_MEANINGS = ("normal", "caution", "warning")

PESOTIF_CLASSES = (
    "car", "bus", "truck", "train", "bike", "motor", "person", "rider",
    "traffic_sign", "traffic_light", "traffic_cone",
)


def validate_member(boxes: np.ndarray, probs: np.ndarray, source: str) -> np.ndarray:
    """Shape, NaN/inf and [0, 1] checks of one member's rows; returns each row's winning score.

    The row maxima (needed anyway) carry NaN and +inf, a global minimum catches -inf and negative
    values: a 25,200-row head is read twice, once of them cheaply.
    """
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise InputError(f"boxes must have shape (N, 4), got {boxes.shape}", source=source)
    if probs.ndim != 2 or probs.shape[0] != boxes.shape[0]:
        raise InputError(
            f"class probabilities must have shape (N, C) with N = {boxes.shape[0]}, got {probs.shape}",
            source=source,
        )
    if not np.isfinite(boxes).all():
        raise InputError("boxes contain NaN or inf", source=source)
    if probs.size == 0:
        return np.zeros(probs.shape[0], dtype=probs.dtype)
    best, low = probs.max(axis=1), probs.min()
    if not (np.isfinite(best).all() and np.isfinite(low)):
        raise InputError("class probabilities contain NaN or inf", source=source)
    high = best.max()
    if low < 0.0 or high > 1.0:
        raise InputError(f"class probabilities outside [0, 1] (min {low:.4g}, max {high:.4g})", source=source)
    return best


class _ClassVectorRows:
    """What both value types share: one box and one class-probability vector per row."""

    boxes: np.ndarray
    probs: np.ndarray

    def __len__(self) -> int:
        return self.boxes.shape[0]

    @property
    def num_classes(self) -> int:
        return self.probs.shape[1]

    @property
    def labels(self) -> np.ndarray:
        """Winning label of each row (argmax of its class vector)."""
        return self.probs.argmax(axis=1) if len(self) else np.zeros(0, dtype=np.int64)

    def _winning_probability(self) -> np.ndarray:
        return self.probs.max(axis=1) if len(self) else np.zeros(0)


@dataclass(frozen=True)
class MemberDetections(_ClassVectorRows):
    """One ensemble member's detections on one image.

    ``boxes`` is ``(N, 4)`` xyxy in pixels of the original image; ``probs`` is ``(N, C)`` with each
    class probability independent in [0, 1] (YOLOv5's logistic classifiers), kept whole through NMS.
    """

    boxes: np.ndarray
    probs: np.ndarray
    member: int = 0
    name: str = ""

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4) if np.size(self.boxes) == 0 \
            else np.asarray(self.boxes, dtype=np.float64)
        probs = np.asarray(self.probs, dtype=np.float64)
        if probs.ndim == 1 and boxes.shape[0] == 0:
            probs = probs.reshape(0, -1)
        validate_member(boxes, probs, self.name or f"member {self.member}")
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "probs", probs)

    @classmethod
    def empty(cls, num_classes: int, member: int = 0, name: str = "") -> MemberDetections:
        return cls(np.zeros((0, 4)), np.zeros((0, num_classes)), member, name)

    @property
    def scores(self) -> np.ndarray:
        """Confidence of each box: its winning class probability."""
        return self._winning_probability()

    @classmethod
    def validated(cls, boxes: np.ndarray, probs: np.ndarray, member: int = 0, name: str = "") -> MemberDetections:
        """For arrays already checked with :func:`validate_member`: no second pass on the hot path."""
        out = object.__new__(cls)
        for key, value in (("boxes", np.asarray(boxes, dtype=np.float64)),
                           ("probs", np.asarray(probs, dtype=np.float64)), ("member", member), ("name", name)):
            object.__setattr__(out, key, value)
        return out

    def select(self, index: np.ndarray) -> MemberDetections:
        return MemberDetections.validated(self.boxes[index], self.probs[index], self.member, self.name)


@dataclass(frozen=True)
class EnsembleObjects(_ClassVectorRows):
    """The ensemble's objects on one image, one row per BSAS-excl cluster.

    ``member_index[i, t]`` is the row of object ``i`` in member ``t``'s detections, or -1 where
    member ``t`` did not detect it; ``detected`` is the count of members that did (``d``) and
    ``members`` the ensemble size ``T``. ``level`` is eq 5 applied to the selected risk score
    (``score``, E* by default; :attr:`scores` holds them all, :attr:`risk` the selected one).
    """

    boxes: np.ndarray              # (M, 4) mean box, xyxy px
    box_std: np.ndarray            # (M, 4) per-coordinate standard deviation
    probs: np.ndarray              # (M, C) mean class-probability vector (eq 2)
    detected: np.ndarray           # (M,) d
    members: int                   # T
    entropy: np.ndarray            # (M,) E_pe (eq 3)
    penalized_entropy: np.ndarray  # (M,) E* (eq 4)
    level: np.ndarray              # (M,) 0/1/2 (eq 5)
    member_index: np.ndarray       # (M, T) int, -1 = not detected by that member
    class_names: tuple[str, ...] = field(default=())
    member_entropy: np.ndarray | None = None  # (M,) mean E_pe (eq 3) of the detecting members; None: unknown
    # (M,) per score name: values given with the objects (a fitted model's, or as saved), which take
    # precedence over those derived from the fields above.
    score_values: Mapping[str, np.ndarray] = field(default_factory=dict)
    score: str = DEFAULT_SCORE     # the risk score ``level`` follows (see sotif.quantify.scores)

    @property
    def scores(self) -> dict[str, np.ndarray]:
        """Every registered risk score these objects have, by name: ``sotif``, ``confidence``, and
        ``epistemic`` when the members' entropies are known, ``learned`` when a model gave it."""
        out = {}
        for name, spec in SCORES.items():
            values = self.score_values.get(name)
            if values is None:
                values = spec.values(self)
            if values is not None:
                out[name] = np.asarray(values, dtype=np.float64)
        return out

    @property
    def risk(self) -> np.ndarray:
        """The values of the selected score (``score``), the one the levels follow (only it is
        computed: it sets every frame's levels)."""
        values = self.score_values.get(self.score)
        if values is None:
            values = SCORES[self.score].values(self)
        if values is None:
            needs = "a fitted model" if SCORES[self.score].fitted else \
                "the members' entropies, saved since sotif records scores"
            raise InputError(f"these objects carry no {self.score!r} score (it needs {needs})")
        return np.asarray(values, dtype=np.float64)

    @property
    def confidence(self) -> np.ndarray:
        """The winning label's probability in the mean class vector."""
        return self._winning_probability()

    def label_names(self) -> list[str]:
        return [self.class_name(int(c)) for c in self.labels]

    def class_name(self, index: int) -> str:
        return self.class_names[index] if index < len(self.class_names) else str(index)

    def select(self, index: np.ndarray | Sequence[int]) -> EnsembleObjects:
        index = np.asarray(index)
        return EnsembleObjects(
            self.boxes[index], self.box_std[index], self.probs[index], self.detected[index],
            self.members, self.entropy[index], self.penalized_entropy[index], self.level[index],
            self.member_index[index], self.class_names,
            None if self.member_entropy is None else self.member_entropy[index],
            {name: values[index] for name, values in self.score_values.items()}, self.score,
        )

    @classmethod
    def empty(cls, num_classes: int, members: int, class_names: Sequence[str] = (),
              score: str = DEFAULT_SCORE) -> EnsembleObjects:
        z4 = np.zeros((0, 4))
        z = np.zeros(0)
        return cls(z4, z4.copy(), np.zeros((0, num_classes)), np.zeros(0, dtype=np.int64), members,
                   z, z.copy(), np.zeros(0, dtype=np.int64), np.zeros((0, members), dtype=np.int64),
                   tuple(class_names), z.copy(), score=score)

    def records(self) -> list[dict[str, Any]]:
        """Every field of every object as plain JSON-ready values (each rounded as the builtin
        ``round`` would, in two array passes: the run log writes these every step)."""
        inner, outer = three_sigma_boxes(self.boxes, self.box_std)
        labels, classes = self.labels.tolist(), self.num_classes
        scores = self.scores
        known = () if self.member_entropy is None else (self.member_entropy,)
        member_index = np.asarray(self.member_index).astype(np.int64).tolist()
        geometry = rounded(np.concatenate([self.boxes, self.box_std, inner, outer], axis=1).reshape(-1, 4, 4), 3)
        fine = rounded(np.concatenate([self.probs, np.stack([self.confidence, self.entropy, self.penalized_entropy,
                                                             *known, *scores.values()], axis=1)], axis=1), 6)
        out = []
        for i, ((box, box_std, inner_box, outer_box), row) in enumerate(zip(geometry, fine)):
            level, label = int(self.level[i]), labels[i]
            confidence, entropy, penalized, *rest = row[classes:]
            out.append({
                "box": box,
                "box_std": box_std,
                "inner_box": inner_box,
                "outer_box": outer_box,
                "probs": row[:classes],
                "label": label,
                "class": self.class_name(label),
                "confidence": confidence,
                "detected": int(self.detected[i]),
                "members": int(self.members),
                "entropy": entropy,
                "penalized_entropy": penalized,
                "level": level,
                "level_name": LEVEL_NAMES[level],
                "level_meaning": LEVEL_MEANINGS[level],
                "member_index": member_index[i],
                **({"member_entropy": rest[0]} if known else {}),
                "scores": dict(zip(scores, rest[len(known):])),
            })
        return out

    @classmethod
    def from_records(cls, records: Sequence[dict[str, Any]], members: int,
                     class_names: Sequence[str] = (), num_classes: int | None = None,
                     source: str = "detections", score: str = DEFAULT_SCORE) -> EnsembleObjects:
        """Inverse of :meth:`records` (used to score saved detections without re-running models).

        Saved ``scores`` are read as they were written (recomputing them from the rounded fields
        would add rounding noise to their ranking). Lines written before sotif saved scores have
        none: the scores that follow from the fields are derived from them, and the others
        (``epistemic`` without ``member_entropy``, ``learned``) are absent.
        """
        if not records:
            return cls.empty(num_classes if num_classes is not None else len(class_names), members, class_names,
                             score)
        try:
            boxes = np.array([r["box"] for r in records], dtype=np.float64).reshape(-1, 4)
            std = np.array([r["box_std"] for r in records], dtype=np.float64).reshape(-1, 4)
            probs = np.array([r["probs"] for r in records], dtype=np.float64)
            detected = np.array([r["detected"] for r in records], dtype=np.int64)
            entropy = np.array([r["entropy"] for r in records], dtype=np.float64)
            pen = np.array([r["penalized_entropy"] for r in records], dtype=np.float64)
            level = np.array([r["level"] for r in records], dtype=np.int64)
            member_index = np.array([r["member_index"] for r in records], dtype=np.int64).reshape(len(records), -1)
            member_entropy = (np.array([r["member_entropy"] for r in records], dtype=np.float64)
                              if all("member_entropy" in r for r in records) else None)
            saved = {name: np.array([r["scores"][name] for r in records], dtype=np.float64)
                     for name in SCORES if all(name in (r.get("scores") or {}) for r in records)}
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed object record ({exc})", source=source) from None
        if probs.ndim != 2:
            raise InputError("objects have class vectors of different lengths", source=source)
        return cls(boxes, std, probs, detected, members, entropy, pen, level, member_index, tuple(class_names),
                   member_entropy, saved, score)


def three_sigma_boxes(boxes: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The dashed boxes of Fig. 3/10: corners moved in (inner) and out (outer) by 3σ."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    std = np.asarray(std, dtype=np.float64).reshape(-1, 4)
    grow = 3.0 * std * np.array([-1.0, -1.0, 1.0, 1.0])
    outer = boxes + grow
    inner = boxes - grow
    centre = np.concatenate([(boxes[:, :2] + boxes[:, 2:]) / 2] * 2, axis=1)
    # An inner box whose corners crossed is meaningless; collapse that axis onto the centre.
    crossed_x = inner[:, 0] > inner[:, 2]
    crossed_y = inner[:, 1] > inner[:, 3]
    inner[crossed_x, 0] = inner[crossed_x, 2] = centre[crossed_x, 0]
    inner[crossed_y, 1] = inner[crossed_y, 3] = centre[crossed_y, 1]
    return inner, outer


def rounded(values: Any, digits: int) -> list:
    """``values`` (an array of any shape) as nested lists of ``round(float(v), digits)``, equal to
    the builtin's to the bit but in one array pass (a log step rounds a few hundred numbers).
    ``rint(v·10^d) / 10^d`` (np.round's way) divides exactly rounded, so it is the builtin's double
    wherever ``rint`` picks the builtin's integer: unless ``v·10^d`` lies within a few ulps of a
    half, where the product's own rounding may have crossed it. Those few (a tolerance of 4 ulps
    that also takes every value beyond 2^49, non-finite values and overflows) take the builtin."""
    values = np.asarray(values, dtype=np.float64)
    scale = 10.0 ** digits
    with np.errstate(over="ignore", invalid="ignore"):
        scaled = values * scale
        whole = np.rint(scaled)
        out = whole / scale
        close = ~(np.abs(np.abs(scaled - whole) - 0.5) > np.abs(scaled) * 2.0 ** -50)
    if close.any():
        out[close] = [round(v, digits) for v in values[close].tolist()]
    return out.tolist()

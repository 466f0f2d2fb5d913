"""Member calibration, applied: each member's raw class scores mapped onto the probability that a
box is a correct detection of that class, before NMS.

Heads report different kinds of number (objectness × class, independent sigmoids, FastestDet's
ranking score); eq 3 reads every class column as a probability. A member's calibration (fitted by
``sotif ensemble calibrate``, :mod:`sotif.evaluation.member_calibration`; stored in the manifest,
:mod:`sotif.data.manifest`) is one monotone piecewise-linear map per class column: the class's own
map where the calibration data had enough of that class, the member's pooled map otherwise. It is
applied to every column of every candidate, so NMS, the confidence threshold, BSAS-excl and eq 3
all see calibrated probabilities.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from sotif.data.manifest import validate_calibration
from sotif.errors import InputError


@dataclass(frozen=True)
class ScoreMap:
    """A monotone map of [0, 1] onto [0, 1], linear between knots (``score[0] = 0``, ``score[-1] = 1``)."""

    score: np.ndarray
    probability: np.ndarray

    @classmethod
    def from_json(cls, knots: Mapping[str, Sequence[float]]) -> ScoreMap:
        return cls(np.asarray(knots["score"], dtype=np.float64), np.asarray(knots["probability"], dtype=np.float64))

    def to_json(self, digits: int = 6) -> dict[str, list[float]]:
        return {"score": [round(float(v), digits) for v in self.score],
                "probability": [round(float(v), digits) for v in self.probability]}

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        return np.interp(scores, self.score, self.probability)

    def lowest_score_reaching(self, probability: float) -> float:
        """The smallest raw score the map takes to ``probability`` or above (inf if none does)."""
        above = int(np.searchsorted(self.probability, probability, side="left"))
        if above == 0:
            return 0.0
        if above == self.probability.size:
            return float("inf")
        x0, x1 = self.score[above - 1], self.score[above]
        y0, y1 = self.probability[above - 1], self.probability[above]   # y0 < probability <= y1
        return float(x0 + (probability - y0) / (y1 - y0) * (x1 - x0))


@dataclass(frozen=True)
class MemberCalibration:
    """One member's maps by class name (``classes``), ``pooled`` for every other class.

    ``source`` and ``key`` say where the record came from, so that a class the member does not
    have is reported against the manifest's key.
    """

    pooled: ScoreMap
    classes: Mapping[str, ScoreMap] = field(default_factory=dict)
    source: str | None = None
    key: str = "calibration"

    @classmethod
    def from_record(cls, record: Mapping, source: str | None = None, key: str = "calibration"
                    ) -> MemberCalibration | None:
        """A manifest member's ``calibration`` record; None for an empty one (no calibration)."""
        validate_calibration(record, source, key)
        if not record:
            return None
        return cls(ScoreMap.from_json(record["pooled"]),
                   {name: ScoreMap.from_json(knots) for name, knots in record.get("classes", {}).items()},
                   source, key)

    def columns(self, class_names: Sequence[str]) -> ColumnCalibration:
        """The maps in the order of a member's class columns."""
        index = {name: c for c, name in enumerate(class_names)}
        missing = [name for name in self.classes if name not in index]
        if missing:
            raise InputError(f"{self.key}.classes.{missing[0]}: the member has no class {missing[0]!r}",
                             source=self.source)
        return ColumnCalibration(self.pooled, {index[name]: m for name, m in self.classes.items()},
                                 len(class_names))


@dataclass(frozen=True)
class ColumnCalibration:
    """A member's calibration resolved to its class columns: what the ensemble applies per frame."""

    pooled: ScoreMap
    own: Mapping[int, ScoreMap]   # column → that class's own map
    num_classes: int

    def apply(self, probs: np.ndarray) -> np.ndarray:
        """The calibrated ``(N, C)`` class vectors of raw ``probs``: every column through its map."""
        out = self.pooled(probs)
        for column, score_map in self.own.items():
            out[:, column] = score_map(probs[:, column])
        return out

    def raw_floor(self, probability: float) -> float:
        """The lowest raw score any column's map takes to ``probability``: a candidate whose raw
        scores all stay below it cannot reach ``probability`` calibrated, whatever its class."""
        maps = list(self.own.values())
        if len(self.own) < self.num_classes:
            maps.append(self.pooled)
        # A hair lower than the exact inverse: rounding must never drop a candidate NMS would keep.
        return max(0.0, min(m.lowest_score_reaching(probability) for m in maps) - 1e-9)

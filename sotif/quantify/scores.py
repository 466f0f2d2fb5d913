"""Per-object risk scores beyond eq 4, and the one registry that selects a score by name.

Every score is "higher = riskier" and is warned from a threshold on, so eq 5's two thresholds
(θ_lm, θ_mh) give levels for any of them; each score has its own scale and so its own default
thresholds and range. The registry (:data:`SCORES`):

* ``sotif`` — the paper's penalised SOTIF entropy E* (eqs 3-4); the default, for fidelity.
* ``epistemic`` — the members' disagreement, the mutual information between the class vector and
  the member (:func:`epistemic_score`), with the members that did not detect the object counted.
* ``confidence`` — 1 − the winning mean class probability (:func:`confidence_score`).
* ``learned`` — a logistic model over :data:`LEARNED_FEATURES` fitted on labelled data
  (:class:`LogisticScore`; fitting is ``sotif.evaluation.calibration.fit_score``).

The functions are pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sotif.errors import InputError
from sotif.quantify.entropy import max_entropy, sotif_entropy, validate_thresholds

if TYPE_CHECKING:
    from sotif.quantify.types import EnsembleObjects

DEFAULT_SCORE = "sotif"
MI_RESOLUTION = 1e-9  # nats: a mutual information below this is floating-point residue, i.e. 0


def epistemic_score(probs: np.ndarray, member_entropy: np.ndarray, detected: np.ndarray,
                    members: int) -> np.ndarray:
    """Mutual information of eq 3's entropy over all T members, absent members included.

    MI = E_pe(p̄_T) − (1/T)·Σ_t E_pe(p_t), with E_pe the sum of the C binary entropies (eq 3) and
    p̄_T = (1/T)·Σ_t p_t the mean over *all* T members. A member that did not detect the object
    (T − d of them) predicts "nothing here" with certainty: the zero class vector, whose entropy
    is 0. With p̄ the mean over the d detecting members (eq 2) and H̄ the mean of their
    entropies this is

        MI = E_pe((d/T)·p̄) − (d/T)·H̄,

    which is the partial-detection term: an object that only some members see is a disagreement
    even where the members that see it agree (d = 1 would otherwise give MI = 0). MI ≥ 0 because
    each binary entropy is concave; it is 0 when all T members give the same vector.
    """
    share = np.asarray(detected, dtype=np.float64) / float(members)
    probs = np.asarray(probs, dtype=np.float64)
    total = np.atleast_1d(sotif_entropy(probs * share[:, None])) if probs.size else np.zeros(len(share))
    mi = total - share * np.asarray(member_entropy, dtype=np.float64)
    # Identical members leave rounding residue (~1e-16) in the difference; it must not rank objects.
    return np.where(mi > MI_RESOLUTION, mi, 0.0)


def confidence_score(probs: np.ndarray) -> np.ndarray:
    """1 − max_c p_c of the mean class vector (eq 2): how little the winning label is believed."""
    probs = np.asarray(probs, dtype=np.float64)
    return 1.0 - probs.max(axis=1) if probs.shape[0] else np.zeros(0)


# --------------------------------------------------------------------------------- learned
LEARNED_FEATURES = ("entropy", "epistemic", "confidence", "detected_share", "box_spread", "log_box_size")


def learned_features(objects: EnsembleObjects) -> np.ndarray:
    """``(M, 6)`` inputs of the learned score, columns as :data:`LEARNED_FEATURES`:

    E_pe (eq 3, no penalty); the mutual information (:func:`epistemic_score`; NaN where the
    members' entropies are unknown); 1 − max p; d/T; the box's spread, the mean of its four
    coordinate standard deviations over √(w·h); and the box size ln √(w·h) (pixels, at least 1).
    """
    boxes = objects.boxes
    side = np.sqrt(np.maximum(boxes[:, 2] - boxes[:, 0], 1.0) * np.maximum(boxes[:, 3] - boxes[:, 1], 1.0))
    epistemic = (epistemic_score(objects.probs, objects.member_entropy, objects.detected, objects.members)
                 if objects.member_entropy is not None else np.full(len(objects), np.nan))
    return np.column_stack([
        np.asarray(objects.entropy, dtype=np.float64), epistemic, confidence_score(objects.probs),
        np.asarray(objects.detected, dtype=np.float64) / float(objects.members),
        objects.box_std.mean(axis=1) / side, np.log(side),
    ]).reshape(len(objects), len(LEARNED_FEATURES))


@dataclass(frozen=True)
class LogisticScore:
    """P(inaccurate) = σ(b + Σ_j w_j·(x_j − μ_j)/s_j) over :data:`LEARNED_FEATURES`.

    ``mean``/``scale`` standardise each feature as it was on the data the model was fitted on, so
    the weights compare across features. Stored as JSON (:meth:`to_json`) in the thresholds file.
    """

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    # What it was fitted on (dataset, results, folds): informative, so not part of equality.
    fitted_on: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        n = len(LEARNED_FEATURES)
        for name in ("mean", "scale", "weights"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != n or not all(math.isfinite(v) for v in values):
                raise ValueError(f"{name} needs {n} finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, values)
        if any(s <= 0 for s in self.scale):
            raise ValueError("every feature scale must be > 0")
        if not math.isfinite(float(self.bias)):
            raise ValueError("bias must be finite")
        object.__setattr__(self, "bias", float(self.bias))
        object.__setattr__(self, "fitted_on", dict(self.fitted_on or {}))

    def __call__(self, features: np.ndarray) -> np.ndarray:
        z = (np.asarray(features, dtype=np.float64) - np.array(self.mean)) / np.array(self.scale)
        return 1.0 / (1.0 + np.exp(-(z @ np.array(self.weights) + self.bias)))

    def to_json(self) -> dict[str, Any]:
        return {"kind": "logistic", "features": list(LEARNED_FEATURES), "mean": list(self.mean),
                "scale": list(self.scale), "weights": list(self.weights), "bias": self.bias,
                "fitted_on": dict(self.fitted_on)}

    @classmethod
    def from_json(cls, data: Any, source: str = "learned score") -> LogisticScore:
        if not isinstance(data, dict) or data.get("kind") != "logistic":
            raise InputError('expected a learned score {"kind": "logistic", ...}', source=source)
        if list(data.get("features", ())) != list(LEARNED_FEATURES):
            raise InputError(f"a learned score over the features {', '.join(LEARNED_FEATURES)} "
                             f"(got {data.get('features')!r})", source=source)
        try:
            return cls(data["mean"], data["scale"], data["weights"], data["bias"], data.get("fitted_on"))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed learned score ({exc})", source=source) from None


# -------------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class RiskScore:
    """One selectable score: how it is defined, its default thresholds and its range [0, upper]."""

    name: str
    definition: str
    default_thresholds: tuple[float, float]
    upper: float | None                                     # None: unbounded above
    # The values derived from the objects' fields; None where they cannot be (no member entropies,
    # or a fitted score, whose values only the model gives: EnsembleObjects.score_values).
    values: Callable[[EnsembleObjects], np.ndarray | None]
    fitted: bool = False                                    # needs a model fitted on labelled data

    def maximum(self, num_classes: int) -> float:
        """The value that stands for knowing nothing about an object of ``num_classes`` classes: the
        one a track's filtered score grows towards while the track is not seen, and the scale the
        loop's perception risk E_pe is normalised by.

        A bounded score's upper bound. The unbounded ones are in eq 3's nats, and take its maximum
        C·ln 2: the mutual information never exceeds it (MI ≤ E_pe(p̄) ≤ C·ln 2, the members'
        entropies being ≥ 0; a class adds ln 2 when half the members give it 1 and half 0), and
        for E* it is the maximum at full detection: eq 4's penalty reaches C·ln 2·(1 + f_p·(T − 1))
        only by the members missing the object, which a coasting track's growth does not stand for.
        """
        return self.upper if self.upper is not None else max_entropy(num_classes)

    def validate_thresholds(self, thresholds) -> tuple[float, float]:
        """Eq 5's (θ_lm, θ_mh) checked against this score's range."""
        low_medium, medium_high = validate_thresholds(thresholds)
        top = math.inf if self.upper is None else self.upper
        if low_medium < 0.0 or medium_high > top:
            span = f"[0, {self.upper:g}]" if self.upper is not None else "[0, ∞)"
            raise ValueError(f"thresholds {low_medium:g}, {medium_high:g} lie outside the {self.name} score's "
                             f"range {span}; its defaults are {self.default_thresholds[0]:g}, "
                             f"{self.default_thresholds[1]:g}")
        return low_medium, medium_high


def _epistemic(objects: EnsembleObjects) -> np.ndarray | None:
    if objects.member_entropy is None:
        return None
    return epistemic_score(objects.probs, objects.member_entropy, objects.detected, objects.members)


SCORES: dict[str, RiskScore] = {s.name: s for s in (
    RiskScore("sotif", "penalized SOTIF entropy E* = E_pe·(1 + f_p·(T − d)) (eqs 3-4)", (1.2, 1.6), None,
              lambda objects: objects.penalized_entropy),
    RiskScore("epistemic", "mutual information E_pe((d/T)·p̄) − (d/T)·mean member E_pe, absent members "
              "predicting nothing", (0.2, 0.4), None, _epistemic),
    RiskScore("confidence", "1 − max_c p̄_c of the mean class vector (eq 2)", (0.5, 0.7), 1.0,
              lambda objects: confidence_score(objects.probs)),
    RiskScore("learned", "P(inaccurate) of a logistic model over " + ", ".join(LEARNED_FEATURES),
              (0.5, 0.75), 1.0, lambda objects: None, fitted=True),
)}
SCORE_NAMES = tuple(SCORES)


def risk_score(name: str) -> RiskScore:
    """The registered score ``name``; an unknown name is bad input naming the known ones."""
    try:
        return SCORES[name]
    except KeyError:
        raise InputError(f"unknown risk score {name!r}; choose one of {', '.join(SCORE_NAMES)}") from None

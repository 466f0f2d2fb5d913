"""SOTIF entropy (eqs 2-5 of Peng et al.)."""

from __future__ import annotations

import math

import numpy as np

DEFAULT_PENALTY = 0.1
DEFAULT_THRESHOLDS = (1.2, 1.6)
_EPS = 1e-12


def sotif_entropy(probs: np.ndarray) -> np.ndarray | float:
    """Eq 3: E_pe = -Σ_c [p_c ln p_c + (1 - p_c) ln(1 - p_c)] over the last axis.

    Each class is a binary (logistic) classifier, so the maximum is C·ln 2 at p_c = 1/2 for all c.
    Probabilities are clipped away from 0 and 1 so that exact 0/1 give 0, not NaN.
    """
    p = np.clip(np.asarray(probs, dtype=np.float64), _EPS, 1.0 - _EPS)
    h = -(p * np.log(p) + (1.0 - p) * np.log1p(-p)).sum(axis=-1)
    return float(h) if np.ndim(h) == 0 else h


def max_entropy(num_classes: int) -> float:
    return num_classes * math.log(2.0)


def penalized_entropy(entropy, detected, members: int, penalty: float = DEFAULT_PENALTY):
    """Eq 4: E* = E_pe · (1 + f_p · (T - d)), the penalty for a partial detection."""
    detected_arr = np.asarray(detected)
    if np.any(detected_arr < 0) or np.any(detected_arr > members):
        raise ValueError(f"detected count must lie in [0, {members}]")
    if penalty < 0:
        raise ValueError("penalty factor must be >= 0")
    out = np.asarray(entropy, dtype=np.float64) * (1.0 + penalty * (members - detected_arr))
    return float(out) if np.ndim(out) == 0 else out


def uncertainty_level(value, thresholds: tuple[float, float] = DEFAULT_THRESHOLDS):
    """Eq 5: 0 (low, normal) if E* < θ_lm; 1 (medium, caution) if θ_lm ≤ E* < θ_mh; 2 (high, warning)."""
    low_medium, medium_high = validate_thresholds(thresholds)
    v = np.asarray(value, dtype=np.float64)
    level = (v >= low_medium).astype(np.int64) + (v >= medium_high).astype(np.int64)
    return int(level) if np.ndim(level) == 0 else level


def validate_thresholds(thresholds) -> tuple[float, float]:
    try:
        low_medium, medium_high = (float(t) for t in thresholds)
    except (TypeError, ValueError):
        raise ValueError(f"thresholds must be two numbers (θ_lm, θ_mh), got {thresholds!r}") from None
    if not (math.isfinite(low_medium) and math.isfinite(medium_high)) or low_medium > medium_high:
        raise ValueError(f"thresholds need θ_lm ≤ θ_mh, both finite; got {thresholds!r}")
    return low_medium, medium_high

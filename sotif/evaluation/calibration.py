"""Calibration of the uncertainty thresholds θ_lm / θ_mh (eq 5) on a labelled set.

The sweep treats one threshold as "the E* from which a result is warned" and evaluates the
protocol's indicators at every candidate at once (:func:`sweep_cells`). The pair (θ_lm ≤ θ_mh) is
then chosen lexicographically: highest CQS at the warned level (θ_lm for medium+high, θ_mh for
high only), then highest CQS at the other threshold, then lowest FAR, then the lower thresholds,
among the pairs whose FAR at *both* thresholds stays within the ceiling. A threshold that warns
nothing has no false alert and so meets any ceiling (its FAR itself is undefined).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sotif.errors import InputError
from sotif.evaluation.protocol import MatchRule, Results, indicator_arrays, sweep_cells

THRESHOLDS_FORMAT = "sotif-thresholds/1"
MAX_GRID = 512


def threshold_grid(scores: np.ndarray, max_points: int = MAX_GRID) -> np.ndarray:
    """Candidate warning thresholds: midway between consecutive distinct E* values, plus 0 (warn
    everything) and one above the largest (warn nothing).

    With more than ``max_points`` distinct values the values are thinned to quantiles first, so
    the sweep stays exact on small sets and bounded on large ones.
    """
    values = np.unique(np.asarray(scores, dtype=np.float64)[np.isfinite(scores)])
    if values.size == 0:
        return np.array([0.0, 1.0])
    if values.size > max_points:
        values = np.unique(np.quantile(values, np.linspace(0.0, 1.0, max_points)))
    mids = (values[:-1] + values[1:]) / 2.0
    return np.unique(np.concatenate([[0.0], mids, [values[-1] + 1.0]]))


def sweep(results: Results, grid: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``threshold`` and ACR/FAR/CQS/UQS (NaN where undefined) at each candidate warning threshold."""
    grid = threshold_grid(results.score[results.scored]) if grid is None else np.asarray(grid, dtype=np.float64)
    return {"threshold": grid, **indicator_arrays(sweep_cells(results, grid))}


def calibrate(results: Results, rule: MatchRule, far_ceiling: float) -> dict[str, Any]:
    """The θ_lm/θ_mh pair that maximises CQS subject to FAR ≤ ``far_ceiling`` (see module doc)."""
    if not 0.0 <= far_ceiling <= 1.0:
        raise InputError(f"FAR ceiling must lie in [0, 1], got {far_ceiling}")
    if len(results) == 0:
        raise InputError("nothing to calibrate on: the labelled set has no results")
    curve = sweep(results)
    t, cqs, far = curve["threshold"], curve["CQS"], curve["FAR"]
    feasible = np.isnan(far) | (far <= far_ceiling)
    i, j = np.meshgrid(np.arange(t.size), np.arange(t.size), indexing="ij")  # i: θ_lm, j: θ_mh
    primary, secondary = (i, j) if rule.warn == "medium" else (j, i)
    ok = (i <= j) & feasible[i] & feasible[j]
    p, s = primary[ok], secondary[ok]
    far_p = np.nan_to_num(far[p], nan=0.0)
    far_s = np.nan_to_num(far[s], nan=0.0)
    # np.lexsort sorts by the last key first; negate what should be maximised.
    best = np.lexsort((t[s], t[p], far_s, far_p, -cqs[s], -cqs[p]))[0]
    lm, mh = (p[best], s[best]) if rule.warn == "medium" else (s[best], p[best])
    return {
        "format": THRESHOLDS_FORMAT,
        "thresholds": [float(t[lm]), float(t[mh])],
        "warned_levels": rule.to_json()["warned_levels"],
        "far_ceiling": far_ceiling,
        "objective": "max CQS at the warned level subject to FAR <= ceiling at both thresholds",
        "at_theta_lm": _point(curve, lm),
        "at_theta_mh": _point(curve, mh),
        "curve": [_point(curve, k) for k in range(t.size)],
    }


def _point(curve: dict[str, np.ndarray], k: int) -> dict[str, float | None]:
    return {name: (None if np.isnan(v[k]) else round(float(v[k]), 6)) for name, v in curve.items()}

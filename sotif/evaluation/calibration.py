"""Calibration of the uncertainty thresholds θ_lm / θ_mh (eq 5) on a labelled set.

The sweep treats one threshold as "the E* from which a result is warned" and evaluates the
protocol's indicators at every candidate at once (:func:`sweep_cells`). The two thresholds have
different jobs, so they are chosen by different rules (one rule for both would make them equal):

* θ_mh starts the *warning* level, the one the planner reacts to most and whose false alarms
  the paper reports: it maximises CQS among the candidates whose FAR (high warned) stays within
  the ceiling. A threshold that warns nothing has no false alert and so meets any ceiling (its
  FAR is undefined), so one always exists.
* θ_lm starts the *caution* level: it maximises CQS when medium and high are warned, with no
  FAR ceiling, among the candidates ≤ θ_mh.

Ties go to the lower FAR, then to the higher threshold (fewer warnings for the same quality).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sotif.errors import InputError
from sotif.evaluation.protocol import Results, indicator_arrays, sweep_cells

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


def calibrate(results: Results, far_ceiling: float) -> dict[str, Any]:
    """θ_mh maximising CQS with FAR ≤ ``far_ceiling`` when high warns; θ_lm ≤ θ_mh maximising
    CQS when medium and high warn (see module doc)."""
    if not 0.0 <= far_ceiling <= 1.0:
        raise InputError(f"FAR ceiling must lie in [0, 1], got {far_ceiling}")
    if len(results) == 0:
        raise InputError("nothing to calibrate on: the labelled set has no results")
    curve = sweep(results)
    t, cqs, far = curve["threshold"], curve["CQS"], curve["FAR"]

    def best(allowed: np.ndarray) -> int:
        k = np.flatnonzero(allowed)
        # np.lexsort sorts by its last key first: CQS high, then FAR low, then fewer warnings.
        return int(k[np.lexsort((-t[k], np.nan_to_num(far[k], nan=0.0), -cqs[k]))[0]])

    mh = best(np.isnan(far) | (far <= far_ceiling))
    lm = best(t <= t[mh])
    return {
        "format": THRESHOLDS_FORMAT,
        "thresholds": [float(t[lm]), float(t[mh])],
        "far_ceiling": far_ceiling,
        "objective": "theta_mh: max CQS with high warned, FAR <= ceiling; theta_lm <= theta_mh: max CQS with "
                     "medium+high warned; ties: lower FAR, then the higher threshold",
        "at_theta_lm": _point(curve, lm),
        "at_theta_mh": _point(curve, mh),
        "curve": [_point(curve, k) for k in range(t.size)],
    }


def _point(curve: dict[str, np.ndarray], k: int) -> dict[str, float | None]:
    return {name: (None if np.isnan(v[k]) else round(float(v[k]), 6)) for name, v in curve.items()}

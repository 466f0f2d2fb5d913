"""Calibration on a labelled set: the uncertainty thresholds θ_lm / θ_mh (eq 5) of a risk score,
checked on held-out frames, and the fitted model of the ``learned`` score.

The sweep treats one threshold as "the score from which a result is warned" and evaluates the
protocol's indicators at every candidate at once (:func:`sweep_cells`). The two thresholds have
different jobs, so they are chosen by different rules (one rule for both would make them equal):

* θ_mh starts the *warning* level, the one the planner reacts to most and whose false alarms
  the paper reports: it maximises CQS among the candidates whose FAR (high warned) stays within
  the ceiling. A threshold that warns nothing has no false alert and so meets any ceiling (its
  FAR is undefined), so one always exists.
* θ_lm starts the *caution* level: it maximises CQS when medium and high are warned, with no
  FAR ceiling, among the candidates ≤ θ_mh.

Ties go to the lower FAR, then to the higher threshold (fewer warnings for the same quality).

The thresholds are chosen on all the data; the same rule is then cross-validated over frames
(k folds, deterministic by seed): each fold's thresholds are chosen on the other folds and counted
on it, and the held-out cells summed over the folds give the operating point a new set of frames
can expect. A FAR ceiling that this held-out operating point exceeds is refused. A rule that warns
every object (or nearly: ≥ 95 %) or none is reported in ``warnings``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import minimize

from sotif.data.files import read_text
from sotif.errors import InputError
from sotif.evaluation.protocol import CELLS, Results, count_cells, indicator_arrays, indicators, sweep_cells
from sotif.quantify.scores import DEFAULT_SCORE, LEARNED_FEATURES, LogisticScore, learned_features, risk_score

if TYPE_CHECKING:
    from sotif.evaluation.pesotif import Evaluation

THRESHOLDS_FORMAT = "sotif-thresholds/1"
MAX_GRID = 512
DEFAULT_FOLDS = 5
MIN_FRAMES_PER_FOLD = 2
NEARLY_ALL = 0.95  # a rule warning at least this share of the objects is reported as close to warn-all


def threshold_grid(scores: np.ndarray, max_points: int = MAX_GRID, upper: float | None = None) -> np.ndarray:
    """Candidate warning thresholds: midway between consecutive distinct values, plus 0 (warn
    everything) and one above the largest (warn nothing): the largest + 1, or for a score bounded
    by ``upper`` midway to that bound.

    With more than ``max_points`` distinct values the values are thinned to quantiles first, so
    the sweep stays exact on small sets and bounded on large ones.
    """
    values = np.unique(np.asarray(scores, dtype=np.float64)[np.isfinite(scores)])
    if values.size == 0:
        return np.array([0.0, 1.0 if upper is None else upper])
    if values.size > max_points:
        values = np.unique(np.quantile(values, np.linspace(0.0, 1.0, max_points)))
    mids = (values[:-1] + values[1:]) / 2.0
    top = values[-1] + 1.0 if upper is None else (values[-1] + upper) / 2.0 if values[-1] < upper else upper
    return np.unique(np.concatenate([[0.0], mids, [top]]))


def sweep(results: Results, grid: np.ndarray | None = None, upper: float | None = None) -> dict[str, np.ndarray]:
    """``threshold`` and ACR/FAR/CQS/UQS (NaN where undefined) at each candidate warning threshold."""
    grid = threshold_grid(results.score[results.scored], upper=upper) if grid is None \
        else np.asarray(grid, dtype=np.float64)
    return {"threshold": grid, **indicator_arrays(sweep_cells(results, grid))}


def frame_folds(frame: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """The fold (0..folds-1) of each result: its frame's, the frames dealt round-robin in an order
    shuffled by ``seed``, so that every result of a frame is held out together."""
    frames = np.unique(frame)
    order = np.random.default_rng(seed).permutation(frames.size)
    fold_of_frame = np.empty(frames.size, dtype=np.int64)
    fold_of_frame[order] = np.arange(frames.size) % folds
    return fold_of_frame[np.searchsorted(frames, frame)]


def _choose(results: Results, far_ceiling: float, upper: float | None) -> tuple[dict[str, np.ndarray], int, int]:
    """The sweep and the indices of θ_lm and θ_mh in it (module doc)."""
    curve = sweep(results, upper=upper)
    t, cqs, far = curve["threshold"], curve["CQS"], curve["FAR"]

    def best(allowed: np.ndarray) -> int:
        k = np.flatnonzero(allowed)
        # np.lexsort sorts by its last key first: CQS high, then FAR low, then fewer warnings.
        return int(k[np.lexsort((-t[k], np.nan_to_num(far[k], nan=0.0), -cqs[k]))[0]])

    mh = best(np.isnan(far) | (far <= far_ceiling))
    return curve, best(t <= t[mh]), mh


def calibrate(results: Results, far_ceiling: float, *, score: str = DEFAULT_SCORE, folds: int = DEFAULT_FOLDS,
              seed: int = 0) -> dict[str, Any]:
    """θ_mh maximising CQS with FAR ≤ ``far_ceiling`` when high warns; θ_lm ≤ θ_mh maximising
    CQS when medium and high warn; the held-out operating point over ``folds`` folds of frames
    (see module doc). ``results.score`` holds the values of the risk score ``score``.

    Raises :class:`InputError` when the held-out FAR at θ_mh exceeds the ceiling. With fewer than
    ``2·folds`` frames there is no held-out check, and ``warnings`` says so.
    """
    if not 0.0 <= far_ceiling <= 1.0:
        raise InputError(f"FAR ceiling must lie in [0, 1], got {far_ceiling}")
    if len(results) == 0:
        raise InputError("nothing to calibrate on: the labelled set has no results")
    if folds < 2:
        raise InputError(f"a held-out check needs at least 2 folds, got {folds}")
    spec = risk_score(score)
    curve, lm, mh = _choose(results, far_ceiling, spec.upper)
    t = curve["threshold"]
    warnings = _rule_warnings(results, float(t[lm]), float(t[mh]), spec.name)
    held_out = _held_out(results, far_ceiling, folds, seed, spec.upper)
    if held_out["reason"] is not None:
        warnings.append(f"{held_out['reason']}: the operating point is in-sample only")
    elif held_out["at_theta_mh"]["FAR"] is not None and held_out["at_theta_mh"]["FAR"] > far_ceiling:
        raise InputError(
            f"the FAR ceiling {far_ceiling:g} is not met on held-out frames: thresholds chosen on the other "
            f"folds give FAR {held_out['at_theta_mh']['FAR']:.4g} (high warned) over {folds} folds of "
            f"{held_out['frames']} frames (seed {seed}); raise the ceiling or calibrate on more frames")
    return {
        "format": THRESHOLDS_FORMAT,
        "score": spec.name,
        "thresholds": [float(t[lm]), float(t[mh])],
        "far_ceiling": far_ceiling,
        "objective": "theta_mh: max CQS with high warned, FAR <= ceiling; theta_lm <= theta_mh: max CQS with "
                     "medium+high warned; ties: lower FAR, then the higher threshold",
        "at_theta_lm": _point(curve, lm),
        "at_theta_mh": _point(curve, mh),
        "held_out": held_out,
        "warnings": warnings,
        "curve": [_point(curve, k) for k in range(t.size)],
    }


def _rule_warnings(results: Results, theta_lm: float, theta_mh: float, score: str) -> list[str]:
    """What a user must not miss about the chosen rule: a threshold that warns every object or none."""
    values = results.score[results.scored]
    out = []
    for name, theta, level in (("theta_lm", theta_lm, "medium and high"), ("theta_mh", theta_mh, "high")):
        rate = float((values >= theta).mean()) if values.size else 0.0
        if rate == 1.0:
            out.append(f"{name} = {theta:.4g} warns every object ({level} level): the best rule is 'warn all', "
                       f"so the {score} score does not separate inaccurate from accurate results here")
        elif rate >= NEARLY_ALL:
            out.append(f"{name} = {theta:.4g} warns {100 * rate:.1f} % of the objects ({level} level): the best "
                       f"rule is close to 'warn all'")
        elif rate == 0.0:
            out.append(f"{name} = {theta:.4g} warns no object ({level} level): the best rule is 'warn none'"
                       + (" — no threshold that warns meets the FAR ceiling" if name == "theta_mh" else ""))
    return out


def _held_out(results: Results, far_ceiling: float, folds: int, seed: int,
              upper: float | None) -> dict[str, Any]:
    frames = int(np.unique(results.frame).size)
    out: dict[str, Any] = {"folds": folds, "seed": seed, "frames": frames, "reason": None,
                           "at_theta_lm": None, "at_theta_mh": None, "thresholds_per_fold": []}
    if frames < MIN_FRAMES_PER_FOLD * folds:
        out["reason"] = (f"{frames} frames are too few for a held-out check over {folds} folds "
                         f"(needs {MIN_FRAMES_PER_FOLD * folds})")
        return out
    fold = frame_folds(results.frame, folds, seed)
    totals = {"lm": dict.fromkeys(CELLS, 0), "mh": dict.fromkeys(CELLS, 0)}
    for k in range(folds):
        curve, lm, mh = _choose(results.select(fold != k), far_ceiling, upper)
        held = results.select(fold == k)
        for name, index in (("lm", lm), ("mh", mh)):
            for cell, count in count_cells(held, float(curve["threshold"][index])).items():
                totals[name][cell] += count
        out["thresholds_per_fold"].append([float(curve["threshold"][lm]), float(curve["threshold"][mh])])
    for name in ("lm", "mh"):
        values, reasons = indicators(totals[name])
        out[f"at_theta_{name}"] = {**values, "null_reasons": reasons, "cells": totals[name]}
    return out


def _point(curve: dict[str, np.ndarray], k: int) -> dict[str, float | None]:
    return {name: (None if np.isnan(v[k]) else round(float(v[k]), 6)) for name, v in curve.items()}


# ----------------------------------------------------------------------------- learned score
@dataclass(frozen=True)
class FittedScore:
    """The learned score fitted on all results, and each result's value from the model fitted on
    the other folds (``out_of_fold``, aligned with ``Evaluation.all_results``; -inf for a miss),
    which is what an evaluation on the same data may honestly report."""

    model: LogisticScore
    out_of_fold: np.ndarray
    folds: int
    seed: int


def result_features(ev: Evaluation, results: Results) -> np.ndarray:
    """The :data:`LEARNED_FEATURES` of each result's object (NaN rows for misses)."""
    out = np.full((len(results), len(LEARNED_FEATURES)), np.nan)
    has = results.obj >= 0
    for frame in np.unique(results.frame[has]):
        rows = np.flatnonzero(has & (results.frame == frame))
        objects = ev.predictions[frame]
        out[rows] = learned_features(objects)[ev.keep[frame]][results.obj[rows]]
    return out


def fit_logistic(features: np.ndarray, inaccurate: np.ndarray, l2: float = 1.0,
                 fitted_on: dict[str, Any] | None = None) -> LogisticScore:
    """Logistic regression on standardised features, minimising ½·‖w‖²·l2 + Σ_i log-loss_i (the
    bias is not penalised), by L-BFGS from zero: deterministic."""
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(inaccurate, dtype=np.float64)
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    z = (x - mean) / scale

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = theta[:-1], theta[-1]
        logits = z @ w + b
        loss = np.logaddexp(0.0, logits) - y * logits
        residual = 1.0 / (1.0 + np.exp(-logits)) - y
        grad = np.concatenate([z.T @ residual + l2 * w, [residual.sum()]])
        return float(loss.sum() + 0.5 * l2 * w @ w), grad

    theta = minimize(objective, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B").x
    return LogisticScore(tuple(mean), tuple(scale), tuple(theta[:-1]), float(theta[-1]), fitted_on or {})


def fit_score(ev: Evaluation, *, folds: int = DEFAULT_FOLDS, seed: int = 0, l2: float = 1.0) -> FittedScore:
    """Fit the ``learned`` score (P(inaccurate), :class:`LogisticScore`) on the evaluation's
    objects — accurate (0) vs inaccurate (1); misses have no object and do not take part — and
    cross-fit it over ``folds`` folds of frames (deterministic by ``seed``)."""
    results = ev.all_results
    has = results.scored
    x = result_features(ev, results)[has]
    y = ~results.accurate[has]
    if not np.isfinite(x).all():
        raise InputError("the learned score needs every object's member entropies (the epistemic score); "
                         "these detections were saved without them: run the ensemble again")
    if y.all() or not y.any():
        raise InputError("fitting the learned score needs both accurate and inaccurate results")
    frames = int(np.unique(results.frame[has]).size)
    if frames < folds:
        raise InputError(f"cross-fitting the learned score over {folds} folds needs at least {folds} frames "
                         f"with objects, got {frames}")
    fold = frame_folds(results.frame[has], folds, seed)
    out_of_fold = np.full(len(results), -np.inf)
    held = np.empty(int(has.sum()))
    for k in range(folds):
        train = fold != k
        held[~train] = fit_logistic(x[train], y[train], l2)(x[~train])
    out_of_fold[has] = held
    fitted_on = {"dataset": str(ev.ground_truth.root), "objects": int(has.sum()), "inaccurate": int(y.sum()),
                 "frames": frames, "l2": l2, "cross_fitted": {"folds": folds, "seed": seed}}
    return FittedScore(fit_logistic(x, y, l2, fitted_on), out_of_fold, folds, seed)


def calibrate_evaluation(ev: Evaluation, far_ceiling: float, *, fit: bool = False, folds: int = DEFAULT_FOLDS,
                         seed: int = 0) -> dict[str, Any]:
    """``thresholds.json`` for an evaluation: :func:`calibrate` on the evaluation's own score, or
    with ``fit`` the ``learned`` score fitted (:func:`fit_score`) with its thresholds calibrated on
    the cross-fitted values (thresholds chosen on in-sample values of a model fitted on the same
    objects would be optimistic) and its model stored beside them."""
    if not fit:
        return calibrate(ev.results, far_ceiling, score=ev.score, folds=folds, seed=seed)
    fitted = fit_score(ev, folds=folds, seed=seed)
    results = replace(ev.results, score=fitted.out_of_fold[ev.counted])
    return {**calibrate(results, far_ceiling, score="learned", folds=folds, seed=seed),
            "model": fitted.model.to_json()}


# ---------------------------------------------------------------------------- thresholds file
@dataclass(frozen=True)
class ThresholdsFile:
    """What a ``thresholds.json`` says: the score, its (θ_lm, θ_mh) and, for ``learned``, its model."""

    path: Path
    score: str
    thresholds: tuple[float, float]
    model: LogisticScore | None


def read_thresholds(path: str | Path) -> ThresholdsFile:
    """A thresholds file written by :func:`calibrate` / :func:`calibrate_evaluation`; files from
    before scores were selectable (no ``score``) hold E* thresholds."""
    path = Path(path)
    text = read_text(path, "thresholds file")
    try:
        data = json.loads(text)
        lm, mh = (float(v) for v in data["thresholds"])
    except (ValueError, KeyError, TypeError, RecursionError):
        raise InputError('expected {"thresholds": [LM, MH]}', source=str(path)) from None
    spec = risk_score(data.get("score", DEFAULT_SCORE))
    try:
        spec.validate_thresholds((lm, mh))
    except ValueError as exc:
        raise InputError(str(exc), source=str(path)) from None
    model = LogisticScore.from_json(data["model"], source=str(path)) if "model" in data else None
    if spec.fitted and model is None:
        raise InputError(f"thresholds of the {spec.name} score without its model", source=str(path))
    return ThresholdsFile(path, spec.name, (lm, mh), model)

"""Risk scores compared so that warning everything cannot win.

For every registered score (:mod:`sotif.quantify.scores`) and for the warn-all policy as the
reference line, with misses counted and with misses ignored:

* **AUROC** of the score for inaccurate (positive) vs accurate results. With misses counted a
  miss is an inaccurate result that carries no score and is never warned: it ranks below every
  object, so a detector that misses much cannot reach a high AUROC by ranking its own objects well.
* **The operating point at the paper's FAR** (10.8 %): the threshold with the highest ACR among
  those whose FAR ≤ the ceiling (a threshold that warns nothing has no FAR and qualifies, with
  ACR 0); ties go to the lower FAR, then the higher threshold. ACR, FAR, CQS, UQS and the warn
  rate there.
* **Warn rate**: warned objects / objects (a miss is not an object the score could warn).

Warn-all has ACR = 1 with misses ignored and FAR = the share of accurate-easy objects: a score whose
operating point does not beat it on UQS at a lower warn rate does not separate anything.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from sotif.errors import InputError
from sotif.evaluation.calibration import DEFAULT_FOLDS, fit_score, sweep
from sotif.evaluation.protocol import MISS, Results, auroc, count_cells, indicators, set_sizes
from sotif.outputs import document as doc
from sotif.quantify.scores import SCORE_NAMES, SCORES

if TYPE_CHECKING:
    from sotif.evaluation.pesotif import Evaluation

PAPER_FAR = 0.108
WARN_ALL = "warn_all"
POLICIES = ("misses_counted", "misses_ignored")
ROW_KEYS = ("AUROC", "threshold", "ACR", "FAR", "CQS", "UQS", "warn_rate")


def _round(value: float | None) -> float | None:
    return None if value is None or not np.isfinite(value) else round(float(value), 6)


def _at(results: Results, threshold: float) -> dict[str, Any]:
    """Indicators and warn rate when a result is warned iff its score ≥ ``threshold``."""
    cells = count_cells(results, threshold)
    values, reasons = indicators(cells)
    objects = int(results.scored.sum())
    warn_rate = set_sizes(cells)["U"] / objects if objects else None
    if warn_rate is None:
        reasons = {**reasons, "warn_rate": "no objects"}
    return {"threshold": _round(threshold), **values, "warn_rate": _round(warn_rate), "null_reasons": reasons}


def score_auroc(results: Results) -> tuple[float | None, str | None]:
    """AUROC of ``results.score`` for inaccurate vs accurate; the misses among ``results`` (if any)
    are inaccurate and rank below every object (module doc)."""
    positive = ~results.accurate
    if not positive.any():
        return None, "no inaccurate results"
    if positive.all():
        return None, "no accurate results"
    return _round(auroc(results.score[positive], results.score[~positive])), None


def operating_point(results: Results, far_ceiling: float = PAPER_FAR, upper: float | None = None) -> dict[str, Any]:
    """The threshold with the highest ACR at FAR ≤ ``far_ceiling`` and the indicators there (module doc)."""
    curve = sweep(results, upper=upper)
    t, acr, far = curve["threshold"], curve["ACR"], curve["FAR"]
    k = np.flatnonzero(np.isnan(far) | (far <= far_ceiling))
    best = k[np.lexsort((-t[k], np.nan_to_num(far[k], nan=0.0), -np.nan_to_num(acr[k], nan=-1.0)))[0]]
    return _at(results, float(t[best]))


def _row(results: Results, upper: float | None, far_ceiling: float) -> dict[str, Any]:
    value, reason = score_auroc(results)
    point = operating_point(results, far_ceiling, upper)
    reasons = {**point.pop("null_reasons"), **({"AUROC": reason} if reason else {})}
    return {"AUROC": value, **point, "null_reasons": reasons}


def _warn_all(results: Results) -> dict[str, Any]:
    """Every object warned, every miss not (it has nothing to warn): one constant score."""
    everything = replace(results, score=np.where(results.scored, 0.0, -np.inf))
    value, reason = score_auroc(everything)
    row = _at(everything, 0.0)
    return {"AUROC": value, **row, "null_reasons": {**row["null_reasons"], **({"AUROC": reason} if reason else {})}}


def _missing(reason: str) -> dict[str, Any]:
    return {**dict.fromkeys(ROW_KEYS), "null_reasons": {"score": reason}}


def score_report(all_results: Results, values: Mapping[str, np.ndarray | str], *, selected: str,
                 far_ceiling: float = PAPER_FAR, sources: Mapping[str, str] | None = None) -> dict[str, Any]:
    """``metrics.json``'s ``risk_scores``: per policy, one row per score and the warn-all row.

    ``all_results`` includes the misses; ``values[name]`` is that score of each result (-inf for a
    miss), or a string saying why the score is missing. ``sources`` says where a score's values
    came from where that is not the detections themselves (e.g. cross-fitted).
    """
    out: dict[str, Any] = {
        "selected": selected, "far_ceiling": far_ceiling,
        "definitions": {name: SCORES[name].definition for name in SCORE_NAMES},
        "values_from": {name: (sources or {}).get(name, "the detections") for name in SCORE_NAMES},
        "operating_point": f"the threshold with the highest ACR among those with FAR <= {far_ceiling:g} (one that "
                           "warns nothing has no FAR and qualifies); ties: lower FAR, then the higher threshold",
        "warn_rate": "warned objects / objects (misses are never warned)",
        "AUROC": "inaccurate vs accurate results; with misses counted a miss is inaccurate and ranks below "
                 "every object",
    }
    kept = {"misses_counted": np.ones(len(all_results), dtype=bool), "misses_ignored": all_results.outcome != MISS}
    for policy in POLICIES:
        results = all_results.select(kept[policy])
        rows: dict[str, Any] = {}
        for name in SCORE_NAMES:
            v = values.get(name, "not computed")
            rows[name] = _missing(v) if isinstance(v, str) else \
                _row(replace(results, score=np.asarray(v)[kept[policy]]), SCORES[name].upper, far_ceiling)
        rows[WARN_ALL] = _warn_all(results)
        out[policy] = rows
    return out


def compare_scores(ev: Evaluation, *, far_ceiling: float = PAPER_FAR, fit_learned: bool = True,
                   folds: int = DEFAULT_FOLDS, seed: int = 0) -> dict[str, Any]:
    """:func:`score_report` of an evaluation; with ``fit_learned`` the ``learned`` row is the
    score fitted on this very data, cross-fitted (each frame's objects scored by the model fitted
    on the other folds), since a model scored on the objects it was fitted on would flatter itself."""
    values: dict[str, np.ndarray | str] = dict(ev.score_values)
    sources = {}
    if fit_learned:
        try:
            values["learned"] = fit_score(ev, folds=folds, seed=seed).out_of_fold
            sources["learned"] = f"cross-fitted on this data ({folds} folds of frames, seed {seed})"
        except InputError as exc:
            values["learned"] = f"cannot be fitted: {exc}"
    return score_report(ev.all_results, values, selected=ev.score, far_ceiling=far_ceiling, sources=sources)


def score_table(report: Mapping[str, Any]) -> doc.Table:
    """The comparison as one table: a row per score (and warn-all) and policy."""
    def cell(value) -> str:
        return doc.format_value(value, digits=3, missing="—")

    rows = []
    for policy in POLICIES:
        for name, row in report[policy].items():
            why = "; ".join(f"{k}: {v}" for k, v in row["null_reasons"].items() if k in ("score", "AUROC", "UQS"))
            rows.append([name, policy.replace("_", " "), *(cell(row[k]) for k in ROW_KEYS), why])
    return doc.Table(["score", "misses", "AUROC", "threshold", f"ACR (FAR ≤ {report['far_ceiling']:g})", "FAR",
                      "CQS", "UQS", "warn rate", "why missing"], rows)


def score_table_markdown(report: Mapping[str, Any], title: str = "Risk scores") -> str:
    return doc.markdown([doc.Heading(title, 2), score_table(report)])

"""Scoring an ensemble on a labelled dataset: pairing predictions with frames, the results, and
``metrics.json`` (indicators overall and per scenario category, mAP, AUROC, every count).

Predictions come from a saved ``detections.jsonl`` (:func:`pair_detections`) or from running the
ensemble on the dataset's images; either way a :class:`PesotifScorer` sees one
:class:`EnsembleObjects` per ground-truth frame. The scorer's state merges, so a dataset can be
scored in shards (separate processes) and merged into exactly the single-process metrics.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from tqdm import tqdm

from sotif.data.datasets import DatasetProblem, GroundTruth, GroundTruthFrame, read_dataset
from sotif.data.records import FrameDetections, JsonlWriter, read_detections
from sotif.errors import InputError
from sotif.evaluation.calibration import DEFAULT_FOLDS, sweep
from sotif.evaluation.coco import map_from_arrays
from sotif.evaluation.protocol import (
    INDICATORS,
    MISS,
    MatchRule,
    Results,
    count_cells,
    entropy_auroc,
    frame_results,
    indicators,
    outcome_counts,
    set_sizes,
)
from sotif.evaluation.risk import PAPER_FAR, compare_scores, score_report, score_table_markdown
from sotif.parallel import Executor, Throughput
from sotif.perception.classmap import ClassMap
from sotif.perception.detect import (
    DetectedFrame,
    ShardJournal,
    dataset_frame_keys,
    detect_dataset_frames,
    require_some_frame,
    resumable_detections,
)
from sotif.perception.ensemble import Ensemble
from sotif.quantify.entropy import DEFAULT_THRESHOLDS
from sotif.quantify.scores import DEFAULT_SCORE, SCORE_NAMES, SCORES, risk_score
from sotif.quantify.types import EnsembleObjects, MemberDetections

METRICS_FORMAT = "sotif-pesotif-metrics/1"
# The headline numbers of an evaluation, in the order the report's table and the command print them.
HEADLINE = (*INDICATORS, "mAP50", "mAP50_95", "AUROC")


def class_mapping(detector_classes: Sequence[str], dataset_classes: Sequence[str],
                  num_classes: int) -> np.ndarray:
    """Dataset class index of each detector class, -1 for a class the dataset does not annotate.

    Names match as :meth:`ClassMap.by_name` matches them (so COCO's ``motorcycle`` scores as
    PeSOTIF's ``motor``); a detector that names no classes shares the dataset's indices.
    """
    if not detector_classes:
        return np.where(np.arange(num_classes) < len(dataset_classes), np.arange(num_classes), -1)
    mapping = np.full(len(detector_classes), -1, dtype=np.int64)
    for target, sources in enumerate(ClassMap.by_name(detector_classes, dataset_classes).sources):
        mapping[sources] = target
    return mapping


def pair_detections(ground_truth: GroundTruth, frames: Iterable[FrameDetections], *, detections: str,
                    lenient: bool = False) -> tuple[list[EnsembleObjects | None], list[DatasetProblem]]:
    """The saved objects of each ground-truth frame (``None`` where lenient reading skipped it).

    A detections line pairs with the frame whose image it names: the same file, else the longest
    trailing part of its path equal to a frame's name (detections written on another machine or
    from another working directory). A frame without detections, or with two lines, is bad input.
    """
    by_path = {str(Path(f.source).resolve()): k for k, f in enumerate(ground_truth.frames)}
    by_name = {f.name: k for k, f in enumerate(ground_truth.frames)}
    found: list[EnsembleObjects | None] = [None] * len(ground_truth.frames)
    problems: list[DatasetProblem] = []
    unknown = 0
    for record in frames:
        k = _find_frame(record.source, by_path, by_name)
        if k is None:
            unknown += 1
            continue
        if found[k] is not None:
            if not lenient:
                raise InputError(f"a second detections line for {record.source}", source=detections)
            problems.append(DatasetProblem(detections, f"second detections line for {record.source} ignored"))
            continue
        found[k] = record.objects
    if unknown:
        problems.append(DatasetProblem(detections, f"{unknown} detections line(s) name no image of the dataset"))
    if all(f is None for f in found):
        raise InputError("no detections line names an image of the dataset "
                         f"({ground_truth.root})", source=detections)
    for k, objects in enumerate(found):
        if objects is None:
            message = f"no detections for {ground_truth.frames[k].source}"
            if not lenient:
                raise InputError(message, source=detections)
            problems.append(DatasetProblem(detections, message + "; frame skipped"))
    return found, problems


def _find_frame(source: str, by_path: dict[str, int], by_name: dict[str, int]) -> int | None:
    k = by_path.get(str(Path(source).resolve()))
    if k is not None:
        return k
    parts = PurePosixPath(source.replace("\\", "/")).parts
    for start in range(len(parts)):
        k = by_name.get("/".join(parts[start:]))
        if k is not None:
            return k
    return None


def detection_problem(done: DetectedFrame) -> DatasetProblem:
    """Why a frame the ensemble could not process has no objects."""
    return DatasetProblem(done.source, f"detection failed ({done.error}); frame skipped")


def detect_dataset(ensemble: Ensemble, ground_truth: GroundTruth, writer: JsonlWriter | None = None, *,
                   progress: bool = False, executor: Executor | None = None, throughput: Throughput | None = None,
                   journal: ShardJournal | None = None
                   ) -> tuple[list[list[MemberDetections] | None], list[EnsembleObjects | None], list[DatasetProblem]]:
    """:func:`~sotif.perception.detect.detect_dataset_frames` over the dataset's images (on
    ``executor``'s workers, resuming from ``journal``, else here): each frame's member detections
    and objects (``None`` for a frame that failed, which gets a problem)."""
    members: list[list[MemberDetections] | None] = []
    objects: list[EnsembleObjects | None] = []
    problems: list[DatasetProblem] = []
    for done in detect_dataset_frames(ensemble, ground_truth, executor=executor, writer=writer, progress=progress,
                                      throughput=throughput, journal=journal):
        members.append(done.members)
        objects.append(done.objects)
        if done.error is not None:
            problems.append(detection_problem(done))
    return members, objects, problems


@dataclass
class Evaluation:
    """Everything a report needs: the frames scored, their objects, the results and the metrics."""

    ground_truth: GroundTruth
    predictions: list[EnsembleObjects | None]
    labels: list[np.ndarray | None]   # each scored object's dataset class index
    keep: list[np.ndarray | None]     # rows of each frame's objects that were scored
    results: Results                  # as the rule counts them (misses included or not)
    rule: MatchRule
    thresholds: tuple[float, float]
    metrics: dict[str, Any] = field(default_factory=dict)
    all_results: Results | None = None  # every result, misses included, whatever the rule says
    score: str = DEFAULT_SCORE          # the risk score ``results.score`` holds and the thresholds are on
    # Each registered score of every result of ``all_results`` (-inf for a miss), or why it is missing.
    score_values: dict[str, np.ndarray | str] = field(default_factory=dict)

    @property
    def frames(self) -> list[GroundTruthFrame]:
        return self.ground_truth.frames

    @property
    def counted(self) -> np.ndarray:
        """Which of ``all_results`` the rule counts: ``results == all_results.select(counted)``."""
        return counted_by(self.rule, self.all_results)


def counted_by(rule: MatchRule, all_results: Results) -> np.ndarray:
    """The results (misses included) that ``rule`` counts: all of them, or all but the misses."""
    if rule.misses == "ignore":
        return all_results.outcome != MISS
    return np.ones(len(all_results), dtype=bool)


@dataclass(frozen=True)
class ScoringSetup:
    """What every shard of one evaluation shares: the dataset, how results are matched and warned,
    and what went wrong before any frame was scored (reading the dataset, pairing detections)."""

    dataset: str
    class_names: tuple[str, ...]
    thresholds: tuple[float, float]
    rule: MatchRule = MatchRule()
    thresholds_source: str = ""
    unread_frames: int = 0  # frames lenient reading left out: counted, never scored
    problems: tuple[DatasetProblem, ...] = ()
    score: str = DEFAULT_SCORE  # the risk score warned from ``thresholds`` (on its scale)

    def __post_init__(self) -> None:
        try:
            risk_score(self.score).validate_thresholds(self.thresholds)
        except ValueError as exc:
            raise InputError(str(exc)) from None

    @classmethod
    def for_dataset(cls, ground_truth: GroundTruth, *, thresholds: tuple[float, float],
                    rule: MatchRule = MatchRule(), thresholds_source: str = "",
                    problems: Sequence[DatasetProblem] = (), score: str = DEFAULT_SCORE) -> ScoringSetup:
        return cls(str(ground_truth.root), tuple(ground_truth.class_names), tuple(thresholds), rule,
                   thresholds_source, ground_truth.skipped, (*ground_truth.problems, *problems), score)


@dataclass(frozen=True)
class _FrameScore:
    """One frame's share of the scorer's state (``objects`` is None for a frame that was skipped)."""

    ground_truth: GroundTruthFrame
    objects: EnsembleObjects | None
    labels: np.ndarray | None   # dataset class of each scored object
    keep: np.ndarray | None     # rows of ``objects`` that were scored
    results: Results | None     # misses included, whatever the rule says (dropped at compute time)
    unmapped: dict[str, int]    # objects of a class the dataset does not annotate, by class name
    problems: tuple[DatasetProblem, ...]
    scores: dict[str, np.ndarray] | None = None  # each score the objects have, of the scored rows


class PesotifScorer:
    """PeSOTIF scoring as a mergeable metric: :meth:`update` frame by frame, :meth:`merge` the
    scorers of other shards, :meth:`compute` the metrics of every frame seen.

    The state is one entry per frame, keyed by its index in the dataset; nothing is aggregated
    before :meth:`compute`, which concatenates the frames in index order. So every floating-point
    aggregate (the AUROC's ranks, the threshold sweep, faster-coco-eval's mAP) sees the same
    sequence whichever shard finished first, and scoring shards in separate processes and merging
    them gives exactly the single-process ``metrics.json``. A scorer pickles (to come back from a
    worker process) as long as its frames do.
    """

    def __init__(self, setup: ScoringSetup):
        self.setup = setup
        self._frames: dict[int, _FrameScore] = {}
        self._mappings: dict[tuple[tuple[str, ...], int], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._frames)

    def update(self, frame: int, ground_truth: GroundTruthFrame, objects: EnsembleObjects | None,
               problems: Sequence[DatasetProblem] = ()) -> None:
        """Score frame ``frame`` (its index in the dataset): match ``objects`` to ``ground_truth``.

        ``objects`` is None for a frame that could not be scored; ``problems`` say why.
        """
        if frame in self._frames:
            raise ValueError(f"frame {frame} was scored twice")
        if objects is None:
            self._frames[frame] = _FrameScore(ground_truth, None, None, None, None, {}, tuple(problems))
            return
        mapped = self._mapping(objects)[objects.labels]
        rows = np.flatnonzero(mapped >= 0)
        unmapped: dict[str, int] = {}
        for name in (objects.class_name(int(c)) for c in objects.labels[mapped < 0]):
            unmapped[name] = unmapped.get(name, 0) + 1
        scores = {name: values[rows] for name, values in objects.scores.items()}
        selected = self.setup.score
        if selected not in scores and len(rows):
            raise InputError(f"frame {ground_truth.name}: the objects carry no {selected!r} score "
                             f"({SCORES[selected].definition}); they have {', '.join(scores)}")
        results = frame_results(frame, ground_truth.boxes, ground_truth.labels, ground_truth.key,
                                objects.boxes[rows], mapped[rows], objects.confidence[rows],
                                scores.get(selected, np.zeros(0)), replace(self.setup.rule, misses="inaccurate"))
        self._frames[frame] = _FrameScore(ground_truth, objects, mapped[rows], rows, results, unmapped,
                                          tuple(problems), scores)

    def _mapping(self, objects: EnsembleObjects) -> np.ndarray:
        key = (tuple(objects.class_names), objects.num_classes)
        if key not in self._mappings:
            names = self.setup.class_names
            mapping = class_mapping(objects.class_names, names, objects.num_classes)
            if len(objects) and (mapping < 0).all() and names:
                raise InputError(f"none of the detector's classes ({', '.join(objects.class_names[:8])}"
                                 f"{', ...' if len(objects.class_names) > 8 else ''}) is a class of the "
                                 f"dataset ({', '.join(names)})")
            self._mappings[key] = mapping
        return self._mappings[key]

    def merge(self, other: PesotifScorer) -> PesotifScorer:
        """Take in the frames ``other`` scored (a shard of the same evaluation); returns self."""
        if other.setup != self.setup:
            raise ValueError("only scorers of the same evaluation (dataset, rule, thresholds, problems) merge")
        both = self._frames.keys() & other._frames.keys()
        if both:
            raise ValueError(f"frame {min(both)} was scored by both scorers")
        self._frames.update(other._frames)
        return self

    def compute(self) -> dict[str, Any]:
        """The ``metrics.json`` of every frame seen (see :meth:`evaluation`)."""
        return self.evaluation().metrics

    def evaluation(self) -> Evaluation:
        """The frames in index order (a frame's position is its index in the result), their results
        and the metrics."""
        scores = [self._frames[k] for k in sorted(self._frames)]
        all_results = Results.concatenate([replace(s.results, frame=np.full(len(s.results), position, dtype=np.int64))
                                           for position, s in enumerate(scores) if s.results is not None])
        setup = self.setup
        ground_truth = GroundTruth([s.ground_truth for s in scores], setup.class_names, Path(setup.dataset),
                                   list(setup.problems), setup.unread_frames)
        result = Evaluation(ground_truth, [s.objects for s in scores], [s.labels for s in scores],
                            [s.keep for s in scores], all_results.select(counted_by(setup.rule, all_results)),
                            setup.rule, setup.thresholds, all_results=all_results, score=setup.score,
                            score_values=_score_values([s for s in scores if s.results is not None]))
        unmapped: dict[str, int] = {}
        for s in scores:
            for name, count in s.unmapped.items():
                unmapped[name] = unmapped.get(name, 0) + count
        problems = [*setup.problems, *(p for s in scores for p in s.problems)]
        result.metrics = _metrics(result, setup.thresholds_source, problems, unmapped)
        return result


def _score_values(scored: Sequence[_FrameScore]) -> dict[str, np.ndarray | str]:
    """Each score of every result (frames in order, -inf for a miss), or why it is missing: a
    score is there only if every frame with objects has it."""
    out: dict[str, np.ndarray | str] = {}
    for name in SCORE_NAMES:
        lacking = [s.ground_truth.name for s in scored if name not in s.scores and len(s.keep)]
        if lacking:
            why = "needs a fitted model" if SCORES[name].fitted else "needs the members' entropies"
            out[name] = f"not in the detections of {len(lacking)} frame(s), e.g. {lacking[0]} ({why})"
            continue
        parts = []
        for s in scored:
            values = s.scores.get(name, np.zeros(0))
            parts.append(np.where(s.results.obj >= 0, values[np.maximum(s.results.obj, 0)] if values.size else 0.0,
                                  -np.inf))
        out[name] = np.concatenate(parts) if parts else np.zeros(0)
    return out


def score_detected(scorer: PesotifScorer, ground_truth: GroundTruth,
                   detected: Iterable[DetectedFrame]) -> PesotifScorer:
    """Update ``scorer`` with each frame as the ensemble completes it; a frame that failed is
    scored as skipped, with its problem. Returns ``scorer``."""
    for done in detected:
        scorer.update(done.index, ground_truth.frames[done.index], done.objects,
                      () if done.error is None else (detection_problem(done),))
    return scorer


def evaluate(ground_truth: GroundTruth, predictions: Sequence[EnsembleObjects | None], *,
             rule: MatchRule = MatchRule(), thresholds: tuple[float, float],
             thresholds_source: str = "", problems: Sequence[DatasetProblem] = (),
             progress: bool = False, score: str = DEFAULT_SCORE) -> Evaluation:
    """Match, sort and count; ``predictions[i]`` belongs to ``ground_truth.frames[i]`` (None = skipped).
    Results are warned by the risk score ``score`` from ``thresholds`` (on its scale)."""
    if len(predictions) != len(ground_truth.frames):
        raise ValueError("one prediction set per ground-truth frame")
    scorer = PesotifScorer(ScoringSetup.for_dataset(ground_truth, thresholds=thresholds, rule=rule,
                                                    thresholds_source=thresholds_source, problems=problems,
                                                    score=score))
    for k, (frame, objects) in enumerate(tqdm(list(zip(ground_truth.frames, predictions)), desc="scoring",
                                              unit="frame", disable=not progress)):
        scorer.update(k, frame, objects)
    return scorer.evaluation()


def _block(results: Results, warn_threshold: float) -> dict[str, Any]:
    """Indicators, their null reasons and every count for one slice of the results."""
    cells = count_cells(results, warn_threshold)
    values, reasons = indicators(cells)
    return {**values, "null_reasons": reasons, "cells": cells, "sets": set_sizes(cells),
            "outcomes": outcome_counts(results)}


def category_groups(frames: Sequence[GroundTruthFrame]) -> dict[tuple[str, str], list[int]]:
    """Frame indices per (group, category): the full folder (scenario), its trigger and its origin
    (e.g. Natural/Handcraft); frames at the root belong to none.

    The origin is the last level of the taxonomy, so only a folder as deep as the dataset's deepest
    (and at least two deep) has one: its trigger is the folder without it. A shallower folder is all
    trigger: beside ``A/B/C/1.jpg``, ``A/D/2.jpg`` has trigger ``A/D`` and no origin (not trigger ``A``
    and origin ``D``, which would file D as an origin and give ``A`` the A/D frames only).
    """
    depth = max((len(frame.category_parts) for frame in frames), default=0)
    groups: dict[tuple[str, str], list[int]] = {}
    for k, frame in enumerate(frames):
        parts = frame.category_parts
        keys = [("scenario", "/".join(parts))] if parts else []
        if len(parts) == depth >= 2:
            keys += [("trigger", "/".join(parts[:-1])), ("origin", parts[-1])]
        elif parts:
            keys.append(("trigger", "/".join(parts)))
        for key in keys:
            groups.setdefault(key, []).append(k)
    order = {"trigger": 0, "origin": 1, "scenario": 2}
    return dict(sorted(groups.items(), key=lambda kv: (order[kv[0][0]], kv[0][1])))


def _metrics(ev: Evaluation, thresholds_source: str, problems: list[DatasetProblem],
             unmapped: dict[str, int]) -> dict[str, Any]:
    results, rule = ev.results, ev.rule
    warn_t = rule.warn_threshold(ev.thresholds)
    scored = [k for k, p in enumerate(ev.predictions) if p is not None]
    overall = _block(results, warn_t)
    value, reason = entropy_auroc(results)
    coco = map_from_arrays([ev.frames[k] for k in scored],
                           [(ev.predictions[k].boxes[ev.keep[k]], ev.labels[k],
                             ev.predictions[k].confidence[ev.keep[k]]) for k in scored],
                           len(ev.ground_truth.class_names))
    null_reasons = dict(overall["null_reasons"])
    if value is None:
        null_reasons["AUROC"] = reason
    if coco["mAP50"] is None:
        null_reasons["mAP50"] = null_reasons["mAP50_95"] = coco["reason"]
    other = MatchRule(rule.iou_threshold, "high" if rule.warn == "medium" else "medium", rule.misses)
    per_category = []
    frame_index = results.frame
    for (group, category), members in category_groups(ev.frames).items():
        in_group = np.isin(frame_index, members)
        group_scored = [k for k in members if ev.predictions[k] is not None]
        block = _block(results.select(in_group), warn_t)
        per_category.append({"group": group, "category": category, "frames": len(group_scored), **block})
    curve = sweep(results)
    return {
        "format": METRICS_FORMAT,
        "dataset": str(ev.ground_truth.root),
        **{name: overall[name] for name in INDICATORS},
        "mAP50": coco["mAP50"], "mAP50_95": coco["mAP50_95"], "AUROC": value,
        "null_reasons": null_reasons,
        "counts": {
            "frames": len(ev.frames) + ev.ground_truth.skipped, "frames_scored": len(scored),
            "frames_skipped": len(ev.frames) + ev.ground_truth.skipped - len(scored),
            "ground_truth_objects": int(sum(len(ev.frames[k]) for k in scored)),
            "key_objects": int(sum(int(ev.frames[k].key.sum()) for k in scored)),
            "objects": int(sum(len(ev.predictions[k]) for k in scored)),
            "objects_scored": int(sum(len(ev.keep[k]) for k in scored)),
            "objects_outside_dataset_classes": dict(sorted(unmapped.items())),
            "results": len(results),
            **overall["outcomes"], **overall["sets"], **overall["cells"],
        },
        "thresholds": {"theta_lm": ev.thresholds[0], "theta_mh": ev.thresholds[1],
                       "warn_threshold": warn_t, "source": thresholds_source},
        "rule": rule.to_json(),
        "score": ("penalized SOTIF entropy E* (eq 4) as saved with each object" if ev.score == DEFAULT_SCORE
                  else f"the {ev.score} risk score: {SCORES[ev.score].definition}"),
        "score_name": ev.score,
        "risk_scores": score_report(ev.all_results, ev.score_values, selected=ev.score),
        "other_warned_level": {"warned_levels": other.to_json()["warned_levels"],
                               **_block(results, other.warn_threshold(ev.thresholds))},
        "per_category": per_category,
        "acr_far_curve": [{"threshold": round(float(t), 6), "ACR": _num(a), "FAR": _num(f)}
                          for t, a, f in zip(curve["threshold"], curve["ACR"], curve["FAR"])],
        "problems": [p.to_json() for p in problems],
    }


def _num(value: float) -> float | None:
    return None if np.isnan(value) else round(float(value), 6)


def score_dataset(dataset: str | Path, *, detections: str | Path | None = None,
                  ensemble: Callable[[GroundTruth], Ensemble] | None = None,
                  detections_out: str | Path | None = None, rule: MatchRule = MatchRule(),
                  thresholds: tuple[float, float], thresholds_source: str = "", lenient: bool = False,
                  progress: bool = False, score: str = DEFAULT_SCORE, require_labels: bool = False,
                  executor: Executor | None = None, throughput: Throughput | None = None) -> Evaluation:
    """Read the dataset, get one prediction set per frame and score them with a :class:`PesotifScorer`.
    ``require_labels``: a dataset without a labelled object is refused before any model runs
    (:func:`require_labelled`; what calibration needs).

    Predictions come from the saved ``detections`` file, or else from ``ensemble(ground_truth)``
    (a factory, so the models are loaded only after the dataset proved readable) run on every
    image (on ``executor``'s workers in shards, else here), its lines written to ``detections_out``
    in frame order and each frame scored, in frame order, as it completes; the shards an
    interrupted run finished are kept beside ``detections_out`` and a rerun takes them. Results
    are warned by the risk score ``score`` from ``thresholds``; every score is in ``risk_scores``.
    """
    ground_truth = read_dataset(dataset, lenient=lenient)
    if require_labels:
        require_labelled(ground_truth)
    if detections is not None:
        predictions, problems = pair_detections(ground_truth, read_detections(detections),
                                                detections=str(detections), lenient=lenient)
        evaluation = evaluate(ground_truth, predictions, rule=rule, thresholds=thresholds,
                              thresholds_source=thresholds_source, problems=problems, progress=progress, score=score)
        require_scored(evaluation)
        return evaluation
    if ensemble is None:
        raise ValueError("score_dataset needs saved detections or an ensemble")
    scorer = PesotifScorer(ScoringSetup.for_dataset(ground_truth, thresholds=thresholds, rule=rule,
                                                    thresholds_source=thresholds_source, score=score))
    runner = ensemble(ground_truth)
    with resumable_detections(detections_out, runner, dataset_frame_keys(ground_truth)) as (writer, journal):
        score_detected(scorer, ground_truth,
                       detect_dataset_frames(runner, ground_truth, executor=executor, writer=writer,
                                             progress=progress, throughput=throughput, journal=journal))
        evaluation = scorer.evaluation()
        require_scored(evaluation)
    return evaluation


def require_labelled(ground_truth: GroundTruth) -> None:
    """Calibration data needs ground truth: without a labelled object every result is a ghost, and
    thresholds or maps fitted to ghosts alone say nothing about the errors on real objects."""
    if not any(len(frame.boxes) for frame in ground_truth.frames):
        raise InputError("no labelled object in the dataset: calibration needs ground truth (labels/ beside "
                         "images/, or COCO annotations)", source=str(ground_truth.root))


def require_scored(evaluation: Evaluation) -> None:
    """The batch rule: an evaluation in which no frame could be scored (every image unreadable, the
    models failing on each) is no evaluation: refused before it replaces a previous one."""
    problems = evaluation.metrics["problems"]
    require_some_frame(evaluation.metrics["counts"]["frames_scored"],
                       [f"{p['source']}: {p['message']}" for p in problems]
                       or ["no frame of the dataset has predictions"], str(evaluation.ground_truth.root))


def measure_scores(dataset: str | Path, *, ensemble: Callable[[GroundTruth], Ensemble] | None = None,
                   detections: str | Path | None = None, detections_out: str | Path | None = None,
                   far_ceiling: float = PAPER_FAR, folds: int = DEFAULT_FOLDS, seed: int = 0,
                   lenient: bool = False) -> tuple[Evaluation, dict[str, Any], str]:
    """The risk-score table of any ensemble (a factory, as :func:`score_dataset` takes it) or of
    saved detections on a labelled dataset: the evaluation, its :func:`~sotif.evaluation.risk.compare_scores`
    report (``learned`` cross-fitted on this data) and that report as a Markdown table."""
    ev = score_dataset(dataset, detections=detections, ensemble=ensemble, detections_out=detections_out,
                       thresholds=DEFAULT_THRESHOLDS, lenient=lenient)
    report = compare_scores(ev, far_ceiling=far_ceiling, folds=folds, seed=seed)
    return ev, report, score_table_markdown(report)

"""Scoring an ensemble on a labelled dataset: pairing predictions with frames, the results, and
``metrics.json`` (indicators overall and per scenario category, mAP, AUROC, every count).

Predictions come from a saved ``detections.jsonl`` (:func:`pair_detections`) or from running the
ensemble on the dataset's images; either way :func:`evaluate` sees one :class:`EnsembleObjects`
per ground-truth frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from sotif.errors import InputError
from sotif.evaluation.calibration import sweep
from sotif.evaluation.coco import map_from_arrays
from sotif.data.datasets import DatasetProblem, GroundTruth, GroundTruthFrame, read_dataset
from sotif.evaluation.protocol import (
    INDICATORS, MatchRule, Results, auroc, count_cells, frame_results, indicators, outcome_counts,
    set_sizes,
)
from sotif.perception.classmap import ClassMap
from sotif.data.records import FrameDetections, JsonlWriter, error_record, frame_record, read_detections
from sotif.data.sources import read_image
from sotif.quantify.types import EnsembleObjects

METRICS_FORMAT = "sotif-pesotif-metrics/1"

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


def detect_frames(ensemble: Callable[[np.ndarray], EnsembleObjects], ground_truth: GroundTruth,
                  writer: JsonlWriter | None = None, *, progress: bool = False,
                  ) -> tuple[list[EnsembleObjects | None], list[DatasetProblem]]:
    """Run ``ensemble`` on every frame's image; ``writer`` gets each frame's detections line as it
    completes. A frame that fails is recorded (and its line says why) and the run goes on."""
    found: list[EnsembleObjects | None] = []
    problems: list[DatasetProblem] = []
    for k, frame in enumerate(tqdm(ground_truth.frames, desc="detect", unit="frame", disable=not progress)):
        try:
            objects = ensemble(read_image(frame.source))
        except InputError as exc:
            problems.append(DatasetProblem(frame.source, f"detection failed ({exc}); frame skipped"))
            if writer is not None:
                writer.write(error_record(frame.source, k, str(exc)))
            found.append(None)
            continue
        if writer is not None:
            writer.write(frame_record(frame.source, k, frame.width, frame.height, objects))
        found.append(objects)
    return found, problems


@dataclass
class Evaluation:
    """Everything a report needs: the frames scored, their objects, the results and the metrics."""

    ground_truth: GroundTruth
    predictions: list[EnsembleObjects | None]
    labels: list[np.ndarray | None]   # each scored object's dataset class index
    keep: list[np.ndarray | None]     # rows of each frame's objects that were scored
    results: Results
    rule: MatchRule
    thresholds: tuple[float, float]
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def frames(self) -> list[GroundTruthFrame]:
        return self.ground_truth.frames


def evaluate(ground_truth: GroundTruth, predictions: Sequence[EnsembleObjects | None], *,
             rule: MatchRule = MatchRule(), thresholds: tuple[float, float],
             thresholds_source: str = "", problems: Sequence[DatasetProblem] = (),
             progress: bool = False) -> Evaluation:
    """Match, sort and count; ``predictions[i]`` belongs to ``ground_truth.frames[i]`` (None = skipped)."""
    if len(predictions) != len(ground_truth.frames):
        raise ValueError("one prediction set per ground-truth frame")
    num_dataset = len(ground_truth.class_names)
    mappings: dict[tuple[tuple[str, ...], int], np.ndarray] = {}
    parts: list[Results] = []
    labels: list[np.ndarray | None] = []
    keep: list[np.ndarray | None] = []
    unmapped: dict[str, int] = {}
    for k, (frame, objects) in enumerate(tqdm(list(zip(ground_truth.frames, predictions)), desc="scoring",
                                              unit="frame", disable=not progress)):
        if objects is None:
            labels.append(None)
            keep.append(None)
            continue
        key = (tuple(objects.class_names), objects.num_classes)
        if key not in mappings:
            mappings[key] = class_mapping(objects.class_names, ground_truth.class_names, objects.num_classes)
            if len(objects) and (mappings[key] < 0).all() and num_dataset:
                raise InputError(f"none of the detector's classes ({', '.join(objects.class_names[:8])}"
                                 f"{', ...' if len(objects.class_names) > 8 else ''}) is a class of the "
                                 f"dataset ({', '.join(ground_truth.class_names)})")
        mapped = mappings[key][objects.labels]
        rows = np.flatnonzero(mapped >= 0)
        for name in (objects.class_name(int(c)) for c in objects.labels[mapped < 0]):
            unmapped[name] = unmapped.get(name, 0) + 1
        labels.append(mapped[rows])
        keep.append(rows)
        parts.append(frame_results(k, frame.boxes, frame.labels, frame.key, objects.boxes[rows], mapped[rows],
                                   objects.confidence[rows], objects.penalized_entropy[rows], rule))
    results = Results.concatenate(parts)
    result = Evaluation(ground_truth, list(predictions), labels, keep, results, rule, thresholds)
    result.metrics = _metrics(result, thresholds_source, list(ground_truth.problems) + list(problems), unmapped)
    return result


def _block(results: Results, warn_threshold: float) -> dict[str, Any]:
    """Indicators, their null reasons and every count for one slice of the results."""
    cells = count_cells(results, warn_threshold)
    values, reasons = indicators(cells)
    return {**values, "null_reasons": reasons, "cells": cells, "sets": set_sizes(cells),
            "outcomes": outcome_counts(results)}


def category_groups(frames: Sequence[GroundTruthFrame]) -> dict[tuple[str, str], list[int]]:
    """Frame indices per (group, category): the full folder, its trigger (all but the last folder)
    and its origin (the last folder, e.g. Natural/Handcraft); frames at the root belong to none."""
    groups: dict[tuple[str, str], list[int]] = {}
    for k, frame in enumerate(frames):
        parts = frame.category_parts
        keys = [("scenario", "/".join(parts))] if parts else []
        if len(parts) >= 2:
            keys += [("trigger", "/".join(parts[:-1])), ("origin", parts[-1])]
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
    value, reason = auroc(results)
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
        "score": "penalized SOTIF entropy E* (eq 4) as saved with each object",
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
                  ensemble: Callable[[GroundTruth], Callable[[np.ndarray], EnsembleObjects]] | None = None,
                  detections_out: str | Path | None = None, rule: MatchRule = MatchRule(),
                  thresholds: tuple[float, float], thresholds_source: str = "", lenient: bool = False,
                  progress: bool = False) -> Evaluation:
    """Read the dataset, get one prediction set per frame and :func:`evaluate` them.

    Predictions come from the saved ``detections`` file, or else from ``ensemble(ground_truth)``
    (a factory, so the models are loaded only after the dataset proved readable) run on every
    image, its lines written to ``detections_out`` as frames complete.
    """
    ground_truth = read_dataset(dataset, lenient=lenient)
    if detections is not None:
        predictions, problems = pair_detections(ground_truth, read_detections(detections),
                                                detections=str(detections), lenient=lenient)
    elif ensemble is not None:
        runner = ensemble(ground_truth)
        if detections_out is None:
            predictions, problems = detect_frames(runner, ground_truth, progress=progress)
        else:
            with JsonlWriter(detections_out) as writer:
                predictions, problems = detect_frames(runner, ground_truth, writer, progress=progress)
    else:
        raise ValueError("score_dataset needs saved detections or an ensemble")
    return evaluate(ground_truth, predictions, rule=rule, thresholds=thresholds,
                    thresholds_source=thresholds_source, problems=problems, progress=progress)

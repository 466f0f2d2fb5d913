"""Fitting member calibration and θ_aff on labelled data (``sotif ensemble calibrate``).

Each member runs alone, uncalibrated, down to :data:`FIT_MIN_SCORE`; its detections after NMS are
matched to the ground truth (greedy by score, IoU ≥ 0.5 with an unmatched object **of the same
class**), which makes every detection a sample (raw winning score, correct or not). A monotone map
from raw score to P(correct) is fitted per class where the data allows it (≥ ``min_positives``
correct and as many wrong detections of that class in the fit frames), and pooled over the
member's classes for every other class. The frames are split deterministically: two of every three
fit the maps, the third measures the expected calibration error before and after.

The map is isotonic regression (pool-adjacent-violators), interpolated linearly between the
centres of its blocks so that it stays strictly increasing inside the data (ranking within a
class is kept), through (0, 0) below the data (a class the head gave no mass keeps none) and flat
above it, with its ceiling at the top block's Laplace estimate (a finite sample never claims
certainty). See docs/fidelity.md for why isotonic and not Platt or temperature scaling.

θ_aff is recommended from the members' agreement: the IoU of every pair of boxes from different
members matched to the same ground-truth object (counting only boxes that survive the ensemble's
confidence threshold once calibrated), and its :data:`AFFINITY_QUANTILE` quantile, so that about
nine true pairs in ten merge under BSAS-excl.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import isotonic_regression

from sotif.data.datasets import GroundTruth
from sotif.data.manifest import EnsembleManifest, load_manifest, validate_calibration
from sotif.errors import InputError
from sotif.evaluation.pesotif import class_mapping, detect_dataset, require_labelled
from sotif.perception.calibration import ColumnCalibration, MemberCalibration, ScoreMap
from sotif.perception.ensemble import Ensemble, PostprocessConfig
from sotif.quantify.merge import DEFAULT_AFFINITY
from sotif.quantify.nms import box_iou
from sotif.quantify.types import MemberDetections

FIT_MIN_SCORE = 0.05       # members run down to this raw score: the low end of every map is fitted
MATCH_IOU = 0.5            # a correct detection overlaps an object of its class by at least this
HELD_OUT_EVERY = 3         # frame k is held out when k % 3 == 2: fit on two thirds, measure on one
ECE_BINS = 15
MIN_POSITIVES = 30         # a class gets its own map from this many correct (and wrong) fit detections
AFFINITY_QUANTILE = 0.1
_DIGITS = 6


# ------------------------------------------------------------------------------------ the fit
def isotonic_map(scores: np.ndarray, correct: np.ndarray) -> ScoreMap:
    """The monotone map from raw score to P(correct) of the samples ``(scores, correct)``."""
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    correct = np.asarray(correct, dtype=np.float64).reshape(-1)
    if scores.size == 0:
        raise ValueError("no samples to fit a map to")
    # Tied scores are one point of the regression, weighted by how many share it.
    unique, inverse, weight = np.unique(scores, return_inverse=True, return_counts=True)
    hits = np.bincount(inverse, weights=correct, minlength=unique.size)
    fitted = isotonic_regression(hits / weight, weights=weight).x
    starts = np.flatnonzero(np.r_[True, np.diff(fitted) > 0])
    block_weight = np.add.reduceat(weight, starts)
    centre = np.add.reduceat(unique * weight, starts) / block_weight
    value = fitted[starts]
    top_hits = value[-1] * block_weight[-1]
    ceiling = min(value[-1], (top_hits + 1.0) / (block_weight[-1] + 2.0))
    value = np.round(np.minimum(value, ceiling), _DIGITS)
    centre = np.round(centre, _DIGITS)
    # The anchors at 0 and 1 stand in for a centre that falls on them (or that rounding merged).
    inner = (centre > 0.0) & (centre < 1.0) & np.r_[True, np.diff(centre) > 0]
    return ScoreMap(np.r_[0.0, centre[inner], 1.0], np.r_[0.0, value[inner], value[-1]])


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = ECE_BINS) -> float | None:
    """ECE: Σ_b (n_b / N) · |mean confidence_b − accuracy_b| over ``bins`` equal-width bins of [0, 1]."""
    confidence = np.asarray(confidence, dtype=np.float64).reshape(-1)
    correct = np.asarray(correct, dtype=np.float64).reshape(-1)
    if confidence.size == 0:
        return None
    which = np.minimum((confidence * bins).astype(np.int64), bins - 1)
    gap = np.abs(np.bincount(which, weights=confidence, minlength=bins)
                 - np.bincount(which, weights=correct, minlength=bins))
    return float(gap.sum() / confidence.size)


@dataclass(frozen=True)
class Samples:
    """Every detection of one member on the calibration data, one row each."""

    frame: np.ndarray      # the frame's index in the dataset
    score: np.ndarray      # raw winning score
    label: np.ndarray      # the member's winning class
    gt: np.ndarray         # matched ground-truth row of the frame, -1 if the detection is wrong
    boxes: np.ndarray

    def __len__(self) -> int:
        return self.score.shape[0]

    @property
    def correct(self) -> np.ndarray:
        return self.gt >= 0

    def select(self, mask: np.ndarray) -> Samples:
        return Samples(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


def match_same_class(gt_boxes: np.ndarray, gt_labels: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                     scores: np.ndarray, iou_threshold: float = MATCH_IOU) -> np.ndarray:
    """Ground-truth row each detection matches (-1: none): by descending score, the unmatched
    object of the same class with the highest IoU ≥ ``iou_threshold``."""
    match = np.full(len(labels), -1, dtype=np.int64)
    if len(labels) == 0 or len(gt_labels) == 0:
        return match
    iou = box_iou(boxes, gt_boxes)
    iou[(iou < iou_threshold) | (np.asarray(labels)[:, None] != np.asarray(gt_labels)[None, :])] = -1.0
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        j = int(iou[i].argmax())
        if iou[i, j] >= 0.0:
            match[i] = j
            iou[:, j] = -1.0
    return match


def member_samples(ground_truth: GroundTruth, frames: Sequence[int], detections: Sequence[list[MemberDetections]],
                   class_names: Sequence[str]) -> list[Samples]:
    """One :class:`Samples` per member from each frame's member detections (in ``class_names``);
    detections of a class the dataset does not annotate cannot be judged and are left out."""
    mapping = class_mapping(class_names, ground_truth.class_names, len(class_names))
    rows: list[list[tuple]] = [[] for _ in detections[0]] if detections else []
    for k, members in zip(frames, detections):
        frame = ground_truth.frames[k]
        for t, d in enumerate(members):
            labels = d.labels
            judged = mapping[labels] >= 0
            scores, boxes, labels = d.scores[judged], d.boxes[judged], labels[judged]
            gt = match_same_class(frame.boxes, frame.labels, boxes, mapping[labels], scores)
            rows[t].append((np.full(len(labels), k), scores, labels, gt, boxes))
    return [Samples(*(np.concatenate([r[i] for r in member]) if member else np.zeros(0) for i in range(4)),
                    np.concatenate([r[4] for r in member]).reshape(-1, 4) if member else np.zeros((0, 4)))
            for member in rows]


def fit_member(samples: Samples, class_names: Sequence[str], *, min_positives: int = MIN_POSITIVES
               ) -> MemberCalibration:
    """A member's pooled map and the classes with enough samples for their own."""
    if not samples.correct.any():
        raise InputError("no detection of this member matches a ground-truth object of its class: "
                         "nothing to calibrate on")
    pooled = isotonic_map(samples.score, samples.correct)
    own = {}
    for c in np.unique(samples.label):
        mine = samples.label == c
        positives = int(samples.correct[mine].sum())
        if min(positives, int(mine.sum()) - positives) >= min_positives:
            own[class_names[int(c)]] = isotonic_map(samples.score[mine], samples.correct[mine])
    return MemberCalibration(pooled, own)


def calibrated_winning_score(calibration: ColumnCalibration, samples: Samples) -> np.ndarray:
    """Each sample's raw winning score through its class's map."""
    out = calibration.pooled(samples.score)
    for column, score_map in calibration.own.items():
        mine = samples.label == column
        out[mine] = score_map(samples.score[mine])
    return out


# --------------------------------------------------------------------------------------- θ_aff
def affinity_pairs(samples: Sequence[Samples], kept: Sequence[np.ndarray]) -> np.ndarray:
    """IoU of every pair of correct boxes from different members matched to the same object
    (``kept[t]``: which of member t's samples count)."""
    # A member matches an object at most once, so two boxes on one object are two members'.
    by_object: dict[tuple[int, int], list[np.ndarray]] = {}
    for s, mask in zip(samples, kept):
        mine = mask & s.correct
        for k, g, box in zip(s.frame[mine], s.gt[mine], s.boxes[mine]):
            by_object.setdefault((int(k), int(g)), []).append(box)
    ious = [box_iou(boxes, boxes)[np.triu_indices(len(boxes), 1)] for boxes in map(np.array, by_object.values())]
    return np.concatenate(ious) if ious else np.zeros(0)


def recommend_affinity(ious: np.ndarray, quantile: float = AFFINITY_QUANTILE) -> dict[str, Any]:
    """θ_aff at the ``quantile`` of the true pairs' IoU (rounded down to 0.01), and how many of
    them merge at it and at Table II's 0.95; ``affinity_threshold`` is None without any pair."""
    if ious.size == 0:
        return {"affinity_threshold": None, "pairs": 0,
                "reason": "no object was detected correctly by two members"}
    theta = math.floor(float(np.quantile(ious, quantile)) * 100.0) / 100.0
    return {"affinity_threshold": theta, "pairs": int(ious.size), "quantile": quantile,
            "iou_quantiles": {f"q{int(q * 100):02d}": round(float(np.quantile(ious, q)), 4)
                              for q in (0.1, 0.25, 0.5, 0.75)},
            "pairs_merging": {"at_recommended": round(float((ious >= theta).mean()), 4),
                              f"at_{DEFAULT_AFFINITY}": round(float((ious >= DEFAULT_AFFINITY).mean()), 4)}}


def agreement(samples: Sequence[Samples], calibrations: Sequence[ColumnCalibration | None],
              conf_threshold: float) -> dict[str, Any]:
    """:func:`recommend_affinity` over the boxes the ensemble keeps: those whose winning score,
    through the member's calibration where it has one, reaches ``conf_threshold``."""
    kept = [(s.score if c is None else calibrated_winning_score(c, s)) >= conf_threshold
            for s, c in zip(samples, calibrations)]
    return recommend_affinity(affinity_pairs(samples, kept))


def recommend_postprocess(manifest: EnsembleManifest, ground_truth: GroundTruth, *, progress: bool = False
                          ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The post-processing an ensemble should run at, for its manifest: its NMS settings and θ_aff
    from its members' agreement on ``ground_truth`` (Table II's where no object was seen by two
    members); and the :func:`recommend_affinity` report."""
    frames, detections, class_names, deployed = member_detections(manifest, ground_truth, progress=progress)
    samples = member_samples(ground_truth, frames, detections, class_names)
    calibrations = [None if c is None else c.columns(class_names) for c in
                    (MemberCalibration.from_record(m.calibration, str(manifest.path)) for m in manifest.members)]
    affinity = agreement(samples, calibrations, deployed.conf_threshold)
    theta = affinity["affinity_threshold"]
    return {"conf_threshold": deployed.conf_threshold, "iou_threshold": deployed.iou_threshold,
            "affinity_threshold": DEFAULT_AFFINITY if theta is None else theta}, affinity


# --------------------------------------------------------------------------------- the command
def member_detections(manifest: EnsembleManifest, ground_truth: GroundTruth, *, progress: bool = False
                      ) -> tuple[list[int], list[list[MemberDetections]], tuple[str, ...], PostprocessConfig]:
    """Every member's detections, uncalibrated, down to :data:`FIT_MIN_SCORE` (NMS at the
    manifest's IoU), on each frame that could be read; the member taxonomy; the settings the
    calibrated ensemble will run at."""
    deployed = PostprocessConfig(**manifest.postprocess)
    raw = replace(manifest, members=[replace(m, calibration={}) for m in manifest.members])
    fit_config = replace(deployed, conf_threshold=min(FIT_MIN_SCORE, deployed.conf_threshold))
    with Ensemble.from_manifest(raw, config=fit_config) as ensemble:
        for t, cmap in enumerate(ensemble.class_maps):
            if cmap is not None:
                raise InputError(f"members[{t}] reports classes other than the manifest's; a member is "
                                 "calibrated in its own classes, which must be the manifest's",
                                 source=str(manifest.path))
        members, _, _ = detect_dataset(ensemble, ground_truth, progress=progress)
        class_names = tuple(ensemble.class_names)
    frames = [k for k, m in enumerate(members) if m is not None]
    if not frames:
        raise InputError("no frame of the calibration data could be read", source=str(ground_truth.root))
    return frames, [members[k] for k in frames], class_names, deployed


def calibrate_manifest(manifest_path: str | Path, ground_truth: GroundTruth, *, out: str | Path | None = None,
                       min_positives: int = MIN_POSITIVES, dataset_label: str | None = None,
                       progress: bool = False) -> dict[str, Any]:
    """Fit every member's calibration and θ_aff on ``ground_truth``, write the manifest (to ``out``,
    else in place after copying the original to ``<manifest>.bak``) and return the report."""
    if min_positives < 1:
        raise InputError(f"min positives must be >= 1, got {min_positives}")
    require_labelled(ground_truth)
    manifest = load_manifest(manifest_path)
    frames, detections, class_names, deployed = member_detections(manifest, ground_truth, progress=progress)
    samples = member_samples(ground_truth, frames, detections, class_names)
    held_out = [_held_out(s.frame) for s in samples]
    dataset = dataset_label or str(ground_truth.root)
    fit_frames = int((~_held_out(np.array(frames))).sum())
    report_members, calibrations = [], []
    for t, (entry, s, held) in enumerate(zip(manifest.members, samples, held_out)):
        fit, test = s.select(~held), s.select(held)
        try:
            calibration = fit_member(fit, class_names, min_positives=min_positives)
        except InputError as exc:
            raise InputError(f"members[{t}] ({entry.onnx}): {exc}", source=str(manifest.path)) from None
        columns = calibration.columns(class_names)
        after = calibrated_winning_score(columns, test)
        shown = test.score >= deployed.conf_threshold   # what the uncalibrated ensemble would keep
        ece = {"bins": ECE_BINS, "held_out_frames": len(frames) - fit_frames, "detections": len(test),
               "correct": int(test.correct.sum()),
               "before": _round(expected_calibration_error(test.score, test.correct)),
               "after": _round(expected_calibration_error(after, test.correct)),
               "raw_score_at_least_conf": {
                   "conf": deployed.conf_threshold, "detections": int(shown.sum()),
                   "before": _round(expected_calibration_error(test.score[shown], test.correct[shown])),
                   "after": _round(expected_calibration_error(after[shown], test.correct[shown]))}}
        record = {"method": "isotonic", "pooled": calibration.pooled.to_json(),
                  "classes": {name: m.to_json() for name, m in calibration.classes.items()},
                  "fit": {"dataset": dataset, "frames": fit_frames, "detections": len(fit),
                          "correct": int(fit.correct.sum()), "min_score": FIT_MIN_SCORE,
                          "nms_iou": deployed.iou_threshold, "match_iou": MATCH_IOU,
                          "min_positives": min_positives},
                  "ece": ece}
        validate_calibration(record, str(manifest.path), f"members[{t}].calibration")
        entry.calibration = record
        calibrations.append(columns)
        report_members.append({"member": t, "onnx": entry.onnx, "detections": len(s), "correct": int(s.correct.sum()),
                               "classes_with_own_map": sorted(calibration.classes), "ece": ece})
    affinity = agreement(samples, calibrations, deployed.conf_threshold)
    if affinity["affinity_threshold"] is not None:
        manifest.postprocess["affinity_threshold"] = affinity["affinity_threshold"]
    target = Path(out) if out is not None else Path(manifest.path)
    backup = None
    if out is None:
        backup = target.with_name(target.name + ".bak")
        shutil.copy2(target, backup)
    manifest.save(target)
    return {"manifest": str(target), "backup": None if backup is None else str(backup), "dataset": dataset,
            "frames": {"fit": fit_frames, "held_out": len(frames) - fit_frames},
            "members": report_members, "affinity": affinity,
            "postprocess": {k: list(v) if isinstance(v, tuple) else v for k, v in manifest.postprocess.items()}}


def _held_out(frame: np.ndarray) -> np.ndarray:
    return frame % HELD_OUT_EVERY == HELD_OUT_EVERY - 1


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 4)

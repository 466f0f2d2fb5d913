"""How a Deep Ensemble's members do alone and together, and how much they disagree.

For a labelled set (a YOLO training ``.yaml``'s val split, a PeSOTIF folder or a COCO json) this
reports COCO mAP of every member and of the merged ensemble objects, the number of members that
saw each object (``d``, Algorithm 1), the spread of SOTIF entropy over the objects (eqs 3-4), and
the mean entropy of objects that match no ground-truth object (ghosts) against those that do:
the paper's premise is that the former are the uncertain ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from sotif.data.datasets import GroundTruth, GroundTruthFrame, read_dataset
from sotif.data.records import read_detections
from sotif.evaluation.coco import map_from_arrays
from sotif.evaluation.pesotif import Evaluation, class_mapping, detect_dataset, evaluate, pair_detections
from sotif.evaluation.protocol import CORRECT, GHOST, MISCLASSIFIED, MISS, MatchRule
from sotif.parallel import Executor, Throughput
from sotif.perception.detect import dataset_frame_keys, require_some_frame, resumable_detections
from sotif.perception.ensemble import Ensemble, PostprocessConfig
from sotif.quantify.types import MemberDetections


def training_ground_truth(data, split: str = "val") -> GroundTruth:
    """A :class:`~sotif.data.train_data.TrainingData` split as ground truth (no key objects)."""
    frames = []
    for sample in data.splits[split]:
        rows = np.array(sample.labels, dtype=np.float64).reshape(-1, 5)
        cx, cy = rows[:, 1] * sample.width, rows[:, 2] * sample.height
        w, h = rows[:, 3] * sample.width, rows[:, 4] * sample.height
        boxes = np.clip(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1), 0.0,
                        [sample.width, sample.height] * 2)
        frames.append(GroundTruthFrame(str(sample.image), sample.width, sample.height, boxes,
                                       rows[:, 0].astype(np.int64), np.zeros(len(rows), dtype=bool),
                                       sample.image.name))
    return GroundTruth(frames, tuple(data.names), Path(data.source))


def load_ground_truth(path: str | Path, split: str = "val") -> GroundTruth:
    """A dataset ``.yaml`` (its ``split``), else whatever :func:`read_dataset` reads."""
    if Path(path).suffix.lower() in (".yaml", ".yml"):
        from sotif.data.train_data import read_training_data

        return training_ground_truth(read_training_data(path), split)
    return read_dataset(path)


def _stats(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "q25": None, "median": None, "q75": None,
                "max": None}
    q = np.quantile(values, [0.0, 0.25, 0.5, 0.75, 1.0])
    return {"n": int(values.size), "mean": round(float(values.mean()), 4), "std": round(float(values.std()), 4),
            **{k: round(float(v), 4) for k, v in zip(("min", "q25", "median", "q75", "max"), q)}}


def disagreement(ev: Evaluation) -> dict[str, Any]:
    """``d`` and entropy over the objects; entropy of ghosts vs objects matched to a label."""
    scored = [(k, p) for k, p in enumerate(ev.predictions) if p is not None]
    members = scored[0][1].members if scored else 0
    detected = np.concatenate([p.detected for _, p in scored]) if scored else np.zeros(0, dtype=np.int64)
    entropy = np.concatenate([p.entropy for _, p in scored]) if scored else np.zeros(0)
    penalized = np.concatenate([p.penalized_entropy for _, p in scored]) if scored else np.zeros(0)
    r = ev.results
    objects = r.outcome != MISS  # misses have no entropy
    # E_pe of each result, looked up through the frame's kept rows (results index the scored objects).
    e_pe = np.array([ev.predictions[f].entropy[ev.keep[f][o]] for f, o in zip(r.frame[objects], r.obj[objects])])
    outcome, star, confidence = r.outcome[objects], r.score[objects], r.confidence[objects]
    groups = {"ghost": outcome == GHOST, "matched": np.isin(outcome, (CORRECT, MISCLASSIFIED)),
              "correct": outcome == CORRECT}
    return {
        "members": int(members),
        "objects": int(detected.size),
        "objects_d_below_T": int((detected < members).sum()),
        "fraction_d_below_T": round(float((detected < members).mean()), 4) if detected.size else None,
        "d_histogram": {str(d): int((detected == d).sum()) for d in range(1, members + 1)},
        "entropy": _stats(entropy),
        "penalized_entropy": _stats(penalized),
        "by_match": {name: {"objects": int(mask.sum()),
                            **{key: round(float(values[mask].mean()), 4) if mask.any() else None
                               for key, values in (("mean_entropy", e_pe), ("mean_penalized_entropy", star),
                                                   ("mean_confidence", confidence))}}
                     for name, mask in groups.items()},
    }


def member_maps(ground_truth: GroundTruth, members: Sequence[list[MemberDetections] | None],
                class_names: Sequence[str]) -> list[dict[str, Any]]:
    """COCO mAP of each member alone, its classes mapped onto the dataset's by name."""
    scored = [k for k, m in enumerate(members) if m is not None]
    if not scored:
        return []
    mapping = class_mapping(class_names, ground_truth.class_names, len(class_names))
    out = []
    for t in range(len(members[scored[0]])):
        per_frame = []
        for k in scored:
            d = members[k][t]
            labels = mapping[d.labels]
            keep = labels >= 0
            per_frame.append((d.boxes[keep], labels[keep], d.scores[keep]))
        out.append(map_from_arrays([ground_truth.frames[k] for k in scored], per_frame,
                                   len(ground_truth.class_names)))
    return out


def postprocess_json(config: PostprocessConfig) -> dict[str, Any]:
    """The post-processing an ensemble ran with, as JSON (the learned score's model by its weights)."""
    out = {f.name: getattr(config, f.name) for f in fields(config)}
    out["thresholds"] = list(config.thresholds)
    out["learned"] = None if config.learned is None else config.learned.to_json()
    return out


def evaluate_ensemble(ensemble, ground_truth: GroundTruth, *, rule: MatchRule = MatchRule(),
                      detections_out: str | Path | None = None, progress: bool = False,
                      executor: Executor | None = None, throughput: Throughput | None = None) -> dict[str, Any]:
    """Members' and ensemble's mAP plus :func:`disagreement`, as one JSON-ready dict, headed by
    the post-processing the ensemble actually ran with (``conf``, ``iou`` and all of ``postprocess``).
    The frames run on ``executor``'s workers (else here); the result does not depend on where.
    With ``detections_out`` an interrupted run's finished shards are kept beside it for a rerun."""
    with resumable_detections(detections_out, ensemble, dataset_frame_keys(ground_truth)) as (writer, journal):
        members, objects, problems = detect_dataset(ensemble, ground_truth, writer, progress=progress,
                                                    executor=executor, throughput=throughput, journal=journal)
        require_some_frame(sum(o is not None for o in objects), [f"{p.source}: {p.message}" for p in problems],
                           str(ground_truth.root))
    config = ensemble.config
    ev = evaluate(ground_truth, objects, rule=rule, thresholds=config.thresholds, problems=problems,
                  score=config.score)
    return {
        "conf": config.conf_threshold, "iou": config.iou_threshold, "postprocess": postprocess_json(config),
        "dataset": str(ground_truth.root), "frames": len(ground_truth.frames),
        "frames_scored": sum(o is not None for o in objects), "classes": list(ground_truth.class_names),
        "ensemble": {"mAP50": ev.metrics["mAP50"], "mAP50_95": ev.metrics["mAP50_95"]},
        "members": [{"member": name, **m} for name, m in
                    zip(ensemble.member_names, member_maps(ground_truth, members, ensemble.class_names))],
        "disagreement": disagreement(ev),
        "problems": [p.to_json() for p in problems],
    }


def evaluate_saved(detections: str | Path, ground_truth: GroundTruth, *, thresholds: tuple[float, float],
                   rule: MatchRule = MatchRule()) -> dict[str, Any]:
    """:func:`evaluate_ensemble` for a ``detections.jsonl`` (no per-member mAP: it holds only objects)."""
    objects, problems = pair_detections(ground_truth, read_detections(detections), detections=str(detections))
    ev = evaluate(ground_truth, objects, rule=rule, thresholds=thresholds, problems=problems)
    return {
        "dataset": str(ground_truth.root), "detections": str(detections), "frames": len(ground_truth.frames),
        "frames_scored": sum(o is not None for o in objects), "classes": list(ground_truth.class_names),
        "ensemble": {"mAP50": ev.metrics["mAP50"], "mAP50_95": ev.metrics["mAP50_95"]},
        "disagreement": disagreement(ev),
        "problems": [p.to_json() for p in problems],
    }


def score_member(onnx: str | Path, data, split: str = "val") -> dict[str, Any]:
    """COCO mAP of one exported member on a training set's ``split``, at the usual mAP settings
    (confidence 0.001, NMS IoU 0.6: every candidate that could raise the precision-recall curve)."""
    member = Ensemble.from_paths([onnx], class_names=data.names,
                                 config=PostprocessConfig(conf_threshold=0.001, iou_threshold=0.6))
    try:
        ground_truth = training_ground_truth(data, split)
        members, _, _ = detect_dataset(member, ground_truth)
        return member_maps(ground_truth, members, member.class_names)[0]
    finally:
        member.close()

"""Builders for small on-disk datasets (images + PeSOTIF-style labels) used by the evaluation tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from sotif.data.records import JsonlWriter, frame_record
from sotif.quantify.types import PESOTIF_CLASSES, EnsembleObjects


def write_image(path: Path, width: int = 100, height: int = 50, grey: int = 90) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((height, width, 3), grey, dtype=np.uint8)).save(path)
    return path


def write_yolo_frame(root: Path, name: str, lines: list[str] | None, width: int = 100,
                     height: int = 50) -> Path:
    """``images/<name>.png`` and, unless ``lines`` is None, ``labels/<name>.txt``."""
    image = write_image(root / "images" / f"{name}.png", width, height)
    if lines is not None:
        label = root / "labels" / f"{name}.txt"
        label.parent.mkdir(parents=True, exist_ok=True)
        label.write_text("".join(line + "\n" for line in lines))
    return image


def write_coco(path: Path, images: list[dict], annotations: list[dict] | None,
               categories: list[dict]) -> Path:
    data = {"images": images, "categories": categories}
    if annotations is not None:
        data["annotations"] = annotations
    path.write_text(json.dumps(data))
    return path


def ensemble_objects(rows, class_names=PESOTIF_CLASSES, members: int = 5) -> EnsembleObjects:
    """Objects from ``(box xyxy, label, confidence, E*)`` rows; every member saw each object."""
    n, c = len(rows), len(class_names)
    probs = np.full((n, c), 0.01)
    for i, (_, label, conf, _) in enumerate(rows):
        probs[i, label] = conf
    pen = np.array([r[3] for r in rows], float).reshape(-1)
    return EnsembleObjects(np.array([r[0] for r in rows], float).reshape(-1, 4), np.zeros((n, 4)), probs,
                           np.full(n, members), members, pen, pen, np.zeros(n, int),
                           np.tile(np.arange(members), (n, 1)), tuple(class_names))


def write_detections(path: Path, frames: list[tuple[str, int, int, EnsembleObjects]]) -> Path:
    with JsonlWriter(path) as writer:
        for k, (source, width, height, objects) in enumerate(frames):
            writer.write(frame_record(source, k, width, height, objects))
    return path


def score_shard(dataset: str, detections: str, frames: list[int], thresholds: tuple[float, float]):
    """A fresh scorer over the dataset frames ``frames`` (a shard), from saved detections read
    leniently: what one worker process of a sharded evaluation returns."""
    from sotif.data.datasets import read_dataset
    from sotif.data.records import read_detections
    from sotif.evaluation.pesotif import PesotifScorer, ScoringSetup, pair_detections

    ground_truth = read_dataset(dataset, lenient=True)
    predictions, problems = pair_detections(ground_truth, read_detections(detections), detections=detections,
                                            lenient=True)
    scorer = PesotifScorer(ScoringSetup.for_dataset(ground_truth, thresholds=thresholds, problems=problems))
    for k in frames:
        scorer.update(k, ground_truth.frames[k], predictions[k])
    return scorer


def write_simulated_detections(ground_truth, path: Path, seed: int = 0) -> Path:
    """A ``detections.jsonl`` for a labelled dataset, as a noisy ensemble would have saved it
    (:func:`sotif.benchmarks.evaluate.simulated_objects`: misses, jitter, misclassifications, ghosts)."""
    from sotif.benchmarks.evaluate import simulated_objects

    rng = np.random.default_rng(seed)
    with JsonlWriter(path) as writer:
        for k, frame in enumerate(ground_truth.frames):
            objects = simulated_objects(frame.boxes, frame.labels, frame.width, frame.height, rng)
            writer.write(frame_record(frame.source, k, frame.width, frame.height, objects))
    return path

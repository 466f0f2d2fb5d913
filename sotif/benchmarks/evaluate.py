"""``sotif bench evaluate``: scoring N synthetic frames from saved detections, end to end.

A PeSOTIF-style folder (images, 6-column labels, a four-trigger × natural/handcraft taxonomy) and
a ``detections.jsonl`` are generated in a temporary folder first (not timed): each ground-truth
object is detected with probability 0.85 with a jittered box, misclassified with probability 0.1,
and every frame gets a few ghosts; class vectors are noisy around the winning class. What is timed
is the whole of ``sotif evaluate pesotif --detections``: reading the dataset and the detections,
matching, the sets and indicators overall and per category, faster-coco-eval's mAP, the sweep,
and (separately reported) writing the report with its figures.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from sotif.data.records import JsonlWriter, frame_record
from sotif.quantify.entropy import DEFAULT_THRESHOLDS, penalized_entropy, sotif_entropy, uncertainty_level
from sotif.quantify.types import PESOTIF_CLASSES, EnsembleObjects

WIDTH, HEIGHT = 320, 192
TRIGGERS = ("Rain", "Snow", "Particulate", "Illumination")
ORIGINS = ("Natural", "Handcraft")


def write_synthetic_set(root: Path, frames: int, objects_per_frame: int = 8, members: int = 5,
                        seed: int = 0) -> Path:
    """The dataset under ``root``; returns the path of its ``detections.jsonl``."""
    rng = np.random.default_rng(seed)
    classes = len(PESOTIF_CLASSES)
    (root / "classes.txt").parent.mkdir(parents=True, exist_ok=True)
    (root / "classes.txt").write_text("\n".join(PESOTIF_CLASSES) + "\n")
    blank = Image.new("RGB", (WIDTH, HEIGHT), (80, 80, 80))
    detections = root / "detections.jsonl"
    with JsonlWriter(detections) as writer:
        for k in range(frames):
            name = f"Environment/{TRIGGERS[k % 4]}/{ORIGINS[(k // 4) % 2]}/{k}"
            image = root / "images" / f"{name}.png"
            image.parent.mkdir(parents=True, exist_ok=True)
            blank.save(image, compress_level=1)
            n = int(rng.integers(1, 2 * objects_per_frame))
            wh = rng.uniform(0.03, 0.3, (n, 2))
            centre = rng.uniform(wh / 2, 1 - wh / 2)
            labels = rng.integers(0, classes, n)
            key = rng.random(n) < 0.3
            label_file = root / "labels" / f"{name}.txt"
            label_file.parent.mkdir(parents=True, exist_ok=True)
            label_file.write_text("".join(f"{c} {x:.6f} {y:.6f} {w:.6f} {h:.6f} {int(q)}\n"
                                          for c, (x, y), (w, h), q in zip(labels, centre, wh, key)))
            scale = np.array([WIDTH, HEIGHT, WIDTH, HEIGHT])
            gt_boxes = np.concatenate([centre - wh / 2, centre + wh / 2], axis=1) * scale
            writer.write(frame_record(str(image), k, WIDTH, HEIGHT,
                                      simulated_objects(gt_boxes, labels, WIDTH, HEIGHT, rng, members),
                                      ensemble_ms=0.0))
    return detections


def simulated_objects(gt_boxes: np.ndarray, gt_labels: np.ndarray, width: int, height: int,
                      rng: np.random.Generator, members: int = 5) -> EnsembleObjects:
    """An ensemble's objects for one labelled frame, as the module doc describes: each ground-truth
    object found with probability 0.85 (box jittered, misclassified with probability 0.1), a few
    ghosts, and class vectors noisy around the winning class."""
    classes = len(PESOTIF_CLASSES)
    found = rng.random(len(gt_labels)) < 0.85
    ghosts = int(rng.integers(0, 4))
    ghost_xy = rng.uniform(0, [width - 40, height - 40], (ghosts, 2))
    boxes = np.concatenate([gt_boxes[found] + rng.normal(0, 2.0, (int(found.sum()), 4)),
                            np.concatenate([ghost_xy, ghost_xy + rng.uniform(10, 40, (ghosts, 2))], 1)])
    winner = np.concatenate([np.where(rng.random(int(found.sum())) < 0.1,
                                      rng.integers(0, classes, int(found.sum())), gt_labels[found]),
                             rng.integers(0, classes, ghosts)])
    m = len(winner)
    probs = rng.uniform(0.0, 0.2, (m, classes))
    probs[np.arange(m), winner] = rng.uniform(0.3, 0.98, m)
    detected = rng.integers(1, members + 1, m)
    entropy = np.atleast_1d(sotif_entropy(probs)) if m else np.zeros(0)
    pen = np.atleast_1d(penalized_entropy(entropy, detected, members)) if m else np.zeros(0)
    level = np.atleast_1d(uncertainty_level(pen, DEFAULT_THRESHOLDS)) if m else np.zeros(0, dtype=np.int64)
    member_index = np.where(np.arange(members)[None, :] < detected[:, None], 0, -1)
    return EnsembleObjects(boxes.reshape(-1, 4), rng.uniform(0, 3, (m, 4)), probs, detected, members,
                           entropy, pen, level, member_index, PESOTIF_CLASSES)


def run(frames: int = 1000, repeats: int = 3, report: bool = True, seed: int = 0) -> dict:
    from sotif.evaluation.pesotif import score_dataset
    from sotif.evaluation.report import write_report

    with tempfile.TemporaryDirectory(prefix="sotif-bench-eval-") as tmp:
        root = Path(tmp) / "synthetic"
        detections = write_synthetic_set(root, frames, seed=seed)
        score_s, report_s = [], []
        for r in range(repeats):
            t0 = time.perf_counter()
            ev = score_dataset(root, detections=detections, thresholds=DEFAULT_THRESHOLDS)
            t1 = time.perf_counter()
            if report:
                write_report(ev, Path(tmp) / f"out{r}")
            score_s.append(t1 - t0)
            report_s.append(time.perf_counter() - t1)
        counts = ev.metrics["counts"]
    score_median = statistics.median(score_s)
    report_median = statistics.median(report_s) if report else 0.0
    return {
        "benchmark": "evaluate",
        "frames": frames, "repeats": repeats,
        "ground_truth_objects": counts["ground_truth_objects"], "objects": counts["objects"],
        "results": counts["results"],
        "score_median_s": round(score_median, 3),
        "report_median_s": round(report_median, 3),
        "total_median_s": round(score_median + report_median, 3),
        "goal": {"total_median_s_max": 10.0},
    }

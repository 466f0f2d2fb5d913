"""COCO mAP50 and mAP50-95 of ensemble objects against ground truth, through faster-coco-eval.

The ensemble object's score is its confidence (the winning mean class probability) and its class
the winning label. No mAP arithmetic lives here: the frames are converted to COCO dictionaries and
faster-coco-eval's ``COCOeval_faster`` does the matching, the precision envelope and the 101-point
interpolation, exactly as pycocotools would.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from sotif.data.datasets import GroundTruthFrame
from sotif.quantify.types import EnsembleObjects


def coco_map(ground_truth_frames: Sequence[GroundTruthFrame], predicted: Sequence[EnsembleObjects],
             class_names: Sequence[str]) -> dict[str, Any]:
    """``{"mAP50": .., "mAP50_95": ..}`` of ``predicted[i]`` on ``ground_truth_frames[i]``.

    The objects' labels must index ``class_names`` (the dataset's classes). With no ground-truth
    object at all, both values are ``None`` and ``"reason"`` says why.
    """
    return map_from_arrays(
        ground_truth_frames,
        [(p.boxes, p.labels, p.confidence) for p in predicted],
        len(class_names),
    )


def map_from_arrays(ground_truth_frames: Sequence[GroundTruthFrame],
                    predicted: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                    num_classes: int) -> dict[str, Any]:
    """:func:`coco_map` on ``(boxes xyxy px, labels, scores)`` per frame."""
    if len(ground_truth_frames) != len(predicted):
        raise ValueError(f"{len(ground_truth_frames)} frames but {len(predicted)} prediction sets")
    if not any(len(f) for f in ground_truth_frames):
        return {"mAP50": None, "mAP50_95": None, "reason": "no ground-truth objects"}
    from faster_coco_eval import COCO, COCOeval_faster

    images, annotations, detections = [], [], []
    for image_id, (frame, (boxes, labels, scores)) in enumerate(zip(ground_truth_frames, predicted), start=1):
        images.append({"id": image_id, "width": frame.width, "height": frame.height, "file_name": frame.name})
        for box, label in zip(frame.boxes, frame.labels):
            x0, y0, x1, y1 = (float(v) for v in box)
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": int(label) + 1,
                                "bbox": [x0, y0, x1 - x0, y1 - y0], "area": (x1 - x0) * (y1 - y0),
                                "iscrowd": 0})
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        for box, label, score in zip(boxes, np.asarray(labels), np.asarray(scores)):
            x0, y0, x1, y1 = (float(v) for v in box)
            detections.append({"image_id": image_id, "category_id": int(label) + 1,
                               "bbox": [x0, y0, x1 - x0, y1 - y0], "score": float(score)})
    categories = [{"id": c + 1, "name": str(c)} for c in range(num_classes)]
    if not detections:
        return {"mAP50": 0.0, "mAP50_95": 0.0}
    # faster-coco-eval prints its summary table; the numbers are returned, not printed.
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO({"images": images, "annotations": annotations, "categories": categories})
        dt = gt.loadRes(detections)
        ev = COCOeval_faster(gt, dt, iouType="bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    stats = ev.stats
    return {"mAP50_95": round(float(stats[0]), 6), "mAP50": round(float(stats[1]), 6)}

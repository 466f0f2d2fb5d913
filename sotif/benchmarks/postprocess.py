"""``sotif bench postprocess``: NMS + BSAS-excl + entropy vs ensemble-boxes' weighted boxes fusion.

Both get the same T members × N raw candidate boxes with C-class vectors: jittered copies of a set
of true objects (so NMS has duplicates to remove and BSAS has agreeing members to cluster) plus
scattered false candidates.
"""

from __future__ import annotations

import numpy as np

from sotif.errors import InputError
from sotif.quantify.merge import merge_members
from sotif.quantify.nms import nms_members
from sotif.quantify.types import MemberDetections
from sotif.timing import median_call_ms

IMAGE_W, IMAGE_H = 1280.0, 720.0


def synthetic_members(members: int, boxes: int, classes: int, seed: int = 0) -> list[MemberDetections]:
    rng = np.random.default_rng(seed)
    n_objects = max(1, boxes // 3)
    xy = rng.uniform([0, 0], [IMAGE_W - 200, IMAGE_H - 200], (n_objects, 2))
    truth = np.concatenate([xy, xy + rng.uniform(30, 200, (n_objects, 2))], axis=1)
    truth_label = rng.integers(0, classes, n_objects)
    out = []
    for t in range(members):
        pick = rng.integers(0, n_objects, boxes)
        jitter = rng.normal(0, 0.6, (boxes, 4))
        b = truth[pick] + jitter
        probs = rng.uniform(0.0, 0.15, (boxes, classes))
        probs[np.arange(boxes), truth_label[pick]] = rng.uniform(0.3, 0.95, boxes)
        out.append(MemberDetections(b, probs, t))
    return out


def run(members: int = 5, boxes: int = 100, classes: int = 11, repeats: int = 200) -> dict:
    try:
        from ensemble_boxes import weighted_boxes_fusion
    except ImportError:
        raise InputError("the weighted-boxes-fusion baseline needs ensemble-boxes: "
                         "pip install 'sotif[bench]'") from None

    raw = synthetic_members(members, boxes, classes)

    def sotif_pipeline():
        return merge_members(nms_members(raw, 0.45, 0.25))

    scale = np.array([IMAGE_W, IMAGE_H, IMAGE_W, IMAGE_H])
    boxes_list = [np.clip(m.boxes / scale, 0, 1) for m in raw]
    scores_list = [m.scores for m in raw]
    labels_list = [m.labels for m in raw]

    def wbf():
        return weighted_boxes_fusion(boxes_list, scores_list, labels_list, iou_thr=0.55, skip_box_thr=0.25)

    objects = sotif_pipeline()
    median_ms = median_call_ms(sotif_pipeline, repeats)
    wbf_ms = median_call_ms(wbf, max(10, repeats // 4))
    return {
        "benchmark": "postprocess",
        "members": members, "boxes_per_member": boxes, "classes": classes, "repeats": repeats,
        "objects": len(objects),
        "median_ms": round(median_ms, 4),
        "wbf_median_ms": round(wbf_ms, 4),
        "speedup": round(wbf_ms / median_ms, 2),
        "goal": {"median_ms_max": 1.0, "speedup_min": 5.0},
    }

"""``sotif bench postprocess``: NMS + BSAS-excl + entropy vs ensemble-boxes' weighted boxes fusion,
and sotif's NMS alone vs torchvision's batched NMS.

All get the same T members × N raw candidate boxes with C-class vectors: jittered copies of a set
of true objects (so NMS has duplicates to remove and BSAS has agreeing members to cluster) plus
scattered false candidates (:data:`FALSE_SHARE` of each member's boxes, anywhere in the image, of
any size and class, most of them scoring above the confidence threshold). ``--boxes 1000`` is the
case torchvision's NMS is compared at.
"""

from __future__ import annotations

import numpy as np

from sotif.errors import InputError
from sotif.quantify.merge import merge_members
from sotif.quantify.nms import nms_members
from sotif.quantify.types import MemberDetections
from sotif.timing import median_call_ms

IMAGE_W, IMAGE_H = 1280.0, 720.0
FALSE_SHARE = 0.3
CONF, IOU = 0.25, 0.45


def synthetic_members(members: int, boxes: int, classes: int, seed: int = 0) -> list[MemberDetections]:
    rng = np.random.default_rng(seed)
    n_false = int(round(boxes * FALSE_SHARE))
    n_true = boxes - n_false
    n_objects = max(1, n_true // 3)
    xy = rng.uniform([0, 0], [IMAGE_W - 200, IMAGE_H - 200], (n_objects, 2))
    truth = np.concatenate([xy, xy + rng.uniform(30, 200, (n_objects, 2))], axis=1)
    truth_label = rng.integers(0, classes, n_objects)
    out = []
    for t in range(members):
        pick = rng.integers(0, n_objects, n_true)
        jittered = truth[pick] + rng.normal(0, 0.6, (n_true, 4))
        corner = rng.uniform([0, 0], [IMAGE_W - 120, IMAGE_H - 120], (n_false, 2))
        scattered = np.concatenate([corner, corner + rng.uniform(8, 120, (n_false, 2))], axis=1)
        probs = rng.uniform(0.0, 0.15, (boxes, classes))
        probs[np.arange(n_true), truth_label[pick]] = rng.uniform(0.3, 0.95, n_true)
        probs[n_true + np.arange(n_false), rng.integers(0, classes, n_false)] = rng.uniform(0.15, 0.6, n_false)
        out.append(MemberDetections(np.concatenate([jittered, scattered]), probs, t))
    return out


def _torchvision_nms(raw: list[MemberDetections]):
    """torchvision's batched NMS on the same candidates and groups (member × label) as
    :func:`nms_members`, one thread; None when torchvision is not installed."""
    try:
        import torch
        from torchvision.ops import batched_nms
    except ImportError:
        return None
    torch.set_num_threads(1)
    boxes = np.concatenate([m.boxes for m in raw])
    probs = np.concatenate([m.probs for m in raw])
    owner = np.repeat(np.arange(len(raw)), [len(m) for m in raw])

    def run():
        scores = probs.max(axis=1)
        keep = np.flatnonzero(scores >= CONF)
        group = owner[keep] * probs.shape[1] + probs[keep].argmax(axis=1)
        return batched_nms(torch.from_numpy(boxes[keep]), torch.from_numpy(scores[keep]),
                           torch.from_numpy(group), IOU)
    return run


def run(members: int = 5, boxes: int = 100, classes: int = 11, repeats: int = 200) -> dict:
    try:
        from ensemble_boxes import weighted_boxes_fusion
    except ImportError:
        raise InputError("the weighted-boxes-fusion baseline needs ensemble-boxes: "
                         "pip install 'sotif[bench]'") from None

    raw = synthetic_members(members, boxes, classes)

    def sotif_nms():
        # No per-member cap: torchvision keeps every survivor too.
        return nms_members(raw, IOU, CONF, max_det=boxes)

    def sotif_pipeline():
        return merge_members(nms_members(raw, IOU, CONF))

    scale = np.array([IMAGE_W, IMAGE_H, IMAGE_W, IMAGE_H])
    boxes_list = [np.clip(m.boxes / scale, 0, 1) for m in raw]
    scores_list = [m.scores for m in raw]
    labels_list = [m.labels for m in raw]

    def wbf():
        return weighted_boxes_fusion(boxes_list, scores_list, labels_list, iou_thr=0.55, skip_box_thr=CONF)

    objects = sotif_pipeline()
    median_ms = median_call_ms(sotif_pipeline, repeats)
    wbf_ms = median_call_ms(wbf, max(10, repeats // 4))
    nms_ms = median_call_ms(sotif_nms, repeats)
    torchvision = _torchvision_nms(raw)
    nms = {"median_ms": round(nms_ms, 4), "kept": sum(len(m) for m in sotif_nms())}
    if torchvision is None:
        nms["torchvision"] = None
    else:
        tv_ms = median_call_ms(torchvision, repeats)
        nms["torchvision"] = {"median_ms": round(tv_ms, 4), "kept": int(len(torchvision())),
                              "speedup": round(tv_ms / nms_ms, 2)}
    return {
        "benchmark": "postprocess",
        "members": members, "boxes_per_member": boxes, "false_share": FALSE_SHARE, "classes": classes,
        "repeats": repeats, "candidates_over_conf": int(sum((m.scores >= CONF).sum() for m in raw)),
        "objects": len(objects),
        "median_ms": round(median_ms, 4),
        "wbf_median_ms": round(wbf_ms, 4),
        "speedup": round(wbf_ms / median_ms, 2),
        "nms": nms,
        "goal": {"median_ms_max": 1.0, "speedup_min": 5.0, "nms_speedup_over_torchvision_min": 1.0},
    }

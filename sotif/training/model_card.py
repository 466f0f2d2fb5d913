"""What the built-in ensemble's model card reports, measured on freshly generated synthetic data.

- mAP50 on the non-key objects of a test split (faster-coco-eval through
  :func:`sotif.evaluation.coco.coco_map`): key objects are removed from the ground truth, and so is
  every ensemble object whose best match (IoU ≥ 0.5, any class) is a key object — a detection of
  a hard object is neither a hit nor a false alarm for the easy-object score.
- Entropy on key vs non-key objects: each ground-truth object takes the ensemble object the PeSOTIF
  protocol matches to it (IoU ≥ 0.5, own class first, else any class); the means and the AUROC of
  entropy for telling key from non-key objects, over matched objects (misses have no entropy and
  are reported as miss rates).
- The sanitation-worker posture sweep (any ensemble reporting a ``person`` class: ``sotif synth
  sweep``): the same worker 20 m ahead in each posture, over frames that differ only in the
  surroundings; the mean of every risk score the objects carry (E_pe, E* = ``sotif``,
  ``epistemic``, ``confidence``, ``learned`` where a model gives it), the share of frames in which
  the ensemble's winning label for the worker is traffic_cone (or person), and the share warned
  (eq 5 level medium or high under the selected score).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sotif.errors import InputError
from sotif.evaluation.protocol import auroc
from sotif.quantify.nms import box_iou
from sotif.quantify.scores import DEFAULT_SCORE
from sotif.quantify.types import PESOTIF_CLASSES, EnsembleObjects
from sotif.synth.camera import Camera
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.world import POSTURES, Actor, EgoPose, Road

MATCH_IOU = 0.5


def gt_matches(gt_boxes: np.ndarray, gt_labels: np.ndarray, objects: EnsembleObjects) -> np.ndarray:
    """For each ground-truth object, the row of the ensemble object the protocol matches to it, or -1
    (:func:`sotif.evaluation.protocol.match_frame`: greedy by confidence, own class first)."""
    from sotif.evaluation.protocol import match_frame

    gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    out = np.full(len(gt_boxes), -1, dtype=np.int64)
    match = match_frame(gt_boxes, gt_labels, objects.boxes, objects.labels, objects.confidence, MATCH_IOU)
    hit = match >= 0
    out[match[hit]] = np.flatnonzero(hit)
    return out


def split_metrics(frames, predicted: Sequence[EnsembleObjects]) -> dict:
    """mAP50 on non-key objects, and entropy of key vs non-key objects (see the module doc)."""
    from sotif.data.datasets import GroundTruthFrame
    from sotif.evaluation.coco import coco_map

    easy_frames, easy_predicted = [], []
    entropy = {True: [], False: []}
    penalised = {True: [], False: []}
    totals = {True: 0, False: 0}
    for frame, objects in zip(frames, predicted):
        easy = ~frame.key
        easy_frames.append(GroundTruthFrame(frame.source, frame.width, frame.height, frame.boxes[easy],
                                            frame.labels[easy], frame.key[easy], frame.name, frame.category))
        keep = np.ones(len(objects), dtype=bool)
        if len(objects) and len(frame):
            iou = box_iou(objects.boxes, frame.boxes)
            best = iou.argmax(axis=1)
            keep = ~((iou.max(axis=1) >= MATCH_IOU) & frame.key[best])
        easy_predicted.append(objects.select(np.flatnonzero(keep)))
        for g, o in enumerate(gt_matches(frame.boxes, frame.labels, objects)):
            key = bool(frame.key[g])
            totals[key] += 1
            if o >= 0:
                entropy[key].append(float(objects.entropy[o]))
                penalised[key].append(float(objects.penalized_entropy[o]))
    all_map = coco_map(frames, predicted, PESOTIF_CLASSES)
    easy_map = coco_map(easy_frames, easy_predicted, PESOTIF_CLASSES)

    def mean(values):
        return round(float(np.mean(values)), 4) if values else None

    def rate(key):
        return round(1.0 - len(entropy[key]) / totals[key], 4) if totals[key] else None

    au = auroc(entropy[True], entropy[False])
    au_pen = auroc(penalised[True], penalised[False])
    return {
        "frames": len(frames),
        "objects": {"key": totals[True], "non_key": totals[False]},
        "mAP50_non_key": easy_map["mAP50"], "mAP50_95_non_key": easy_map["mAP50_95"],
        "mAP50_all": all_map["mAP50"],
        "miss_rate": {"key": rate(True), "non_key": rate(False)},
        "mean_entropy": {"key": mean(entropy[True]), "non_key": mean(entropy[False])},
        "mean_penalized_entropy": {"key": mean(penalised[True]), "non_key": mean(penalised[False])},
        "auroc_entropy_key_vs_non_key": None if au is None else round(au, 4),
        "auroc_penalized_entropy_key_vs_non_key": None if au_pen is None else round(au_pen, 4),
    }


@dataclass(frozen=True)
class SweepRow:
    posture: str
    frames: int
    detected: float            # share of frames in which the worker matched an ensemble object
    mean_entropy: float | None
    mean_penalized_entropy: float | None
    cone_share: float          # share of frames whose winning label for the worker is traffic_cone
    person_share: float
    warned: float              # share of frames in which the worker's level (eq 5, under ``score``) is medium or high
    score: str = DEFAULT_SCORE   # the risk score the levels follow
    # Per risk score the objects carry (sotif.quantify.scores), its mean over the frames the worker was
    # matched in (none where it never was).
    mean_scores: dict[str, float] = field(default_factory=dict)


def posture_sweep(ensemble, frames: int = 40, seed: int = 7, distance: float = 20.0,
                  camera: Camera | None = None, postures: Sequence[str] = POSTURES) -> list[SweepRow]:
    """The sanitation worker at ``distance`` m, once per posture per frame, clear weather.

    Frame k of every posture shares its surroundings (backdrop, small lateral jitter), so the
    postures differ in nothing but the worker. The ensemble's classes are found by name, so any
    taxonomy with a ``person`` works; one without ``traffic_cone`` never labels the worker a cone.
    """
    if frames < 1:
        raise InputError(f"the posture sweep needs at least one frame per posture, got {frames}")
    unknown = [p for p in postures if p not in POSTURES]
    if unknown:
        raise InputError(f"unknown posture {unknown[0]!r}; expected some of {', '.join(POSTURES)}")
    if not distance > 0:
        raise InputError(f"the worker must stand ahead of the camera (distance > 0 m), got {distance}")
    names = tuple(ensemble.class_names)
    if "person" not in names:
        raise InputError(f"the posture sweep needs an ensemble with a person class (its classes: "
                         f"{', '.join(names[:12])}{', ...' if len(names) > 12 else ''})")
    person_label = names.index("person")
    cone_label = names.index("traffic_cone") if "traffic_cone" in names else -1
    score = ensemble.config.score
    camera = camera or Camera()
    road = Road()
    ego = EgoPose(0.0, road.lane_centre(0), 0.0)
    rows = []
    for posture in postures:
        found, cone, person, warned = 0, 0, 0, 0
        ent, pen = [], []
        scores: dict[str, list[float]] = {}
        for k in range(frames):
            rng = np.random.default_rng([seed, k])
            backdrop = Backdrop.random(rng, road, -20.0, 250.0)
            lateral = ego.y - 1.2 + float(rng.uniform(-0.3, 0.3))
            worker = Actor("person", distance, lateral, posture=posture, look="sanitation", height=1.75)
            image, labels = render_frame(camera, ego, [worker], seed=int(rng.integers(2**31 - 1)),
                                         backdrop=backdrop, road=road)
            if not labels:
                continue
            objects = ensemble(image)
            o = gt_matches(np.array([labels[0].box]), np.array([person_label]), objects)[0]
            if o < 0:
                continue
            found += 1
            ent.append(float(objects.entropy[o]))
            pen.append(float(objects.penalized_entropy[o]))
            for name, values in objects.scores.items():
                scores.setdefault(name, []).append(float(values[o]))
            label = int(objects.labels[o])
            cone += label == cone_label
            person += label == person_label
            warned += int(objects.level[o]) >= 1
        rows.append(SweepRow(posture, frames, round(found / frames, 4), _mean(ent), _mean(pen),
                             round(cone / frames, 4), round(person / frames, 4), round(warned / frames, 4), score,
                             {name: _mean(values) for name, values in scores.items()}))
    return rows


def _mean(values: Sequence[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None

import numpy as np

from sotif.data.datasets import GroundTruthFrame
from sotif.evaluation.coco import coco_map, map_from_arrays
from sotif.quantify.types import EnsembleObjects


def _frame(boxes, labels):
    return GroundTruthFrame("x.png", 200, 100, boxes, labels, np.zeros(len(labels), bool), "x.png")


def _objects(boxes, labels, conf, num_classes=2):
    n = len(labels)
    probs = np.full((n, num_classes), 0.01)
    probs[np.arange(n), labels] = conf
    z = np.zeros(n)
    return EnsembleObjects(np.asarray(boxes, float).reshape(-1, 4), np.zeros((n, 4)), probs,
                           np.ones(n, int), 1, z, z, np.zeros(n, int), np.zeros((n, 1), int))


def test_perfect_and_empty_predictions():
    frames = [_frame([[10, 10, 50, 50], [60, 10, 90, 40]], [0, 1])]
    perfect = coco_map(frames, [_objects(frames[0].boxes, [0, 1], [0.9, 0.8])], ("a", "b"))
    assert perfect == {"mAP50": 1.0, "mAP50_95": 1.0}
    assert coco_map(frames, [_objects([], [], [])], ("a", "b")) == {"mAP50": 0.0, "mAP50_95": 0.0}


def test_wrong_class_and_half_shifted_box():
    frames = [_frame([[0, 0, 40, 40], [100, 0, 140, 40]], [0, 0])]
    # one exact hit; one box shifted by a quarter (IoU 0.6): counts at IoU 0.5..0.6, misses above.
    result = map_from_arrays(frames, [([[0, 0, 40, 40], [110, 0, 150, 40]], [0, 0], [0.9, 0.8])], 2)
    assert result["mAP50"] == 1.0
    assert 0.5 < result["mAP50_95"] < 1.0
    wrong = map_from_arrays(frames, [([[0, 0, 40, 40]], [1], [0.9])], 2)
    assert wrong["mAP50"] == 0.0


def test_no_ground_truth_is_null_with_reason():
    result = map_from_arrays([_frame(np.zeros((0, 4)), [])], [([[0, 0, 1, 1]], [0], [0.5])], 2)
    assert result["mAP50"] is None and result["reason"] == "no ground-truth objects"

import numpy as np
import pytest

from sotif.data.datasets import GroundTruthFrame
from sotif.quantify.merge import merge_members
from sotif.quantify.types import MemberDetections
from sotif.training.model_card import auroc, gt_matches, split_metrics

CAR, PERSON, CONE = 0, 6, 10


def _objects(rows):
    """Ensemble objects from (box, class probabilities) rows, every member agreeing."""
    boxes = np.array([r[0] for r in rows], float).reshape(-1, 4)
    probs = np.zeros((len(rows), 11))
    for i, (_, p) in enumerate(rows):
        for c, v in p.items():
            probs[i, c] = v
    return merge_members([MemberDetections(boxes, probs, t) for t in range(3)])


def _frame(rows, name):
    return GroundTruthFrame(name, 200, 100, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], name)


def test_non_key_map_ignores_hard_objects_and_entropy_separates_them():
    frames = [
        _frame([([0, 0, 20, 20], CAR, False), ([50, 0, 60, 30], PERSON, True)], "a"),
        _frame([([10, 10, 40, 40], CONE, False), ([100, 10, 110, 40], PERSON, True), ([150, 0, 160, 9], CAR, True)],
               "b"),
    ]
    predicted = [
        _objects([([0, 0, 20, 20], {CAR: 0.95}), ([50, 0, 60, 30], {PERSON: 0.5, CONE: 0.45})]),
        # The hard person is called a cone, uncertainly; the hard car is missed.
        _objects([([10, 10, 40, 40], {CONE: 0.9}), ([100, 10, 110, 40], {CONE: 0.55, PERSON: 0.4})]),
    ]
    m = split_metrics(frames, predicted)
    assert m["objects"] == {"key": 3, "non_key": 2}
    assert m["mAP50_non_key"] == pytest.approx(1.0)   # the misclassified hard person is no false alarm
    assert m["mAP50_all"] < 1.0
    assert m["miss_rate"] == {"key": pytest.approx(1 / 3, abs=1e-3), "non_key": 0.0}
    assert m["mean_entropy"]["key"] > m["mean_entropy"]["non_key"]
    assert m["auroc_entropy_key_vs_non_key"] == 1.0


def test_gt_matches_inverts_the_protocol_matching():
    objects = _objects([([0, 0, 10, 10], {CAR: 0.9}), ([30, 0, 40, 10], {CONE: 0.8})])
    match = gt_matches(np.array([[30, 0, 40, 10], [60, 0, 70, 10], [0, 0, 10, 11]]), np.array([PERSON, CAR, CAR]),
                       objects)
    assert match.tolist() == [1, -1, 0]


def test_auroc():
    assert auroc([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert auroc([1.0], [1.0]) == 0.5
    assert auroc([], [1.0]) is None

import numpy as np
from hypothesis import given, settings, strategies as st

from sotif import MemberDetections, nms
from sotif.quantify.nms import box_iou, nms_indices


def test_class_aware_keeps_overlapping_boxes_of_other_classes_and_whole_vectors():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 10], [50, 50, 60, 60]], float)
    probs = np.array([[0.9, 0.1, 0.3], [0.8, 0.2, 0.1], [0.1, 0.7, 0.2], [0.2, 0.1, 0.05]])
    dets = MemberDetections(boxes, probs, 0)
    kept = nms(dets, iou_threshold=0.5, conf_threshold=0.25)
    np.testing.assert_allclose(kept.boxes, boxes[[0, 2]])
    np.testing.assert_allclose(kept.probs, probs[[0, 2]])     # the full class vector survives
    agnostic = nms(dets, iou_threshold=0.5, conf_threshold=0.25, agnostic=True)
    np.testing.assert_allclose(agnostic.boxes, boxes[[0]])
    assert len(nms(dets, conf_threshold=0.15)) == 3            # the last box passes a lower threshold


def test_box_iou_by_hand():
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]]))
    np.testing.assert_allclose(iou, [[50 / 150, 0.0, 1.0]])


def reference_nms(boxes, scores, thr):
    order = list(np.argsort(-scores, kind="stable"))
    keep = []
    while order:
        i = order.pop(0)
        keep.append(i)
        order = [j for j in order if box_iou(boxes[[i]], boxes[[j]])[0, 0] <= thr]
    return keep


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.sampled_from([0.3, 0.5, 0.7]))
def test_matches_textbook_greedy_nms(seed, n, thr):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 50, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 30, (n, 2))], axis=1)
    scores = rng.random(n)
    assert nms_indices(boxes, scores, thr).tolist() == reference_nms(boxes, scores, thr)


def test_a_long_chain_of_partly_overlapping_boxes_matches_textbook_greedy_nms():
    # Each box overlaps the next above the threshold, the one after next below it, and the scores
    # fall along the chain: every array pass settles two boxes, so most go pair by pair.
    x = np.arange(80) * 2.0
    boxes = np.column_stack([x, np.zeros(80), x + 10.0, np.full(80, 10.0)])
    scores = np.linspace(1.0, 0.1, 80)
    assert nms_indices(boxes, scores, 0.5).tolist() == reference_nms(boxes, scores, 0.5)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 5), st.booleans())
def test_batched_members_match_one_member_at_a_time(seed, members, agnostic):
    from sotif.quantify.nms import nms_members

    rng = np.random.default_rng(seed)
    dets = []
    for t in range(members):
        n = int(rng.integers(0, 40))
        xy = rng.uniform(0, 60, (n, 2))
        dets.append(MemberDetections(np.concatenate([xy, xy + rng.uniform(5, 30, (n, 2))], axis=1),
                                     rng.random((n, 3)), t))
    batched = nms_members(dets, 0.5, 0.3, agnostic, max_det=7)
    for d, b in zip(dets, batched):
        assert b.member == d.member
        np.testing.assert_array_equal(b.boxes, nms(d, 0.5, 0.3, agnostic, 7).boxes)
        if agnostic:                             # and the textbook greedy NMS agrees
            keep = np.flatnonzero(d.scores >= 0.3)
            greedy = reference_nms(d.boxes[keep], d.scores[keep], 0.5)[:7]
            np.testing.assert_array_equal(b.boxes, d.boxes[keep][greedy])

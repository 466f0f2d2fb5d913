import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import sotif
from sotif import MemberDetections
from sotif.quantify.types import three_sigma_boxes


def member(t, boxes, labels, confs, num_classes=3):
    probs = np.full((len(boxes), num_classes), 0.05)
    probs[np.arange(len(boxes)), labels] = confs
    return MemberDetections(np.array(boxes, float).reshape(-1, 4), probs, t)


def hand_case():
    m0 = member(0, [[0, 0, 10, 10], [20, 20, 30, 30]], [0, 1], [0.9, 0.8])
    m1 = member(1, [[0, 0, 10, 10.2], [50, 50, 60, 60]], [0, 0], [0.85, 0.6])
    m2 = member(2, [[0, 0, 10, 10], [20, 20, 30, 30]], [1, 1], [0.7, 0.75])
    # Both boxes of member 3 fit cluster 0; the more confident one (row 1) takes it.
    m3 = member(3, [[0, 0, 10, 10.1], [0, 0, 10, 10]], [0, 0], [0.7, 0.9])
    return [m0, m1, m2, m3]


def test_bsas_excl_worked_by_hand():
    index = sotif.bsas_excl(hand_case())
    expected = [
        [0, 0, -1, 1],     # A, A' (IoU 0.980), member 3's confident box
        [1, -1, 1, -1],    # B and member 2's B (same label)
        [-1, 1, -1, -1],   # member 1's lone box
        [-1, -1, 0, -1],   # member 2's box on A has another winning label: new cluster
        [-1, -1, -1, 0],   # member 3's second box on A: exclusivity forbids joining cluster 0
    ]
    np.testing.assert_array_equal(index, expected)


def test_merged_statistics_by_hand():
    objects = sotif.merge_members(hand_case())
    assert len(objects) == 5
    np.testing.assert_array_equal(objects.detected, [3, 2, 1, 1, 1])
    np.testing.assert_allclose(objects.boxes[0], [0, 0, 10, (10 + 10.2 + 10) / 3])
    np.testing.assert_allclose(objects.box_std[0], [0, 0, 0, np.std([10, 10.2, 10])])
    # eq 2 over the three detecting members: class 0 = mean(0.9, 0.85, 0.9)
    np.testing.assert_allclose(objects.probs[0], [(0.9 + 0.85 + 0.9) / 3, 0.05, 0.05])
    e = sotif.sotif_entropy(objects.probs[0])
    assert objects.entropy[0] == pytest.approx(e)
    assert objects.penalized_entropy[0] == pytest.approx(e * (1 + 0.1 * (4 - 3)))
    assert objects.penalized_entropy[2] == pytest.approx(objects.entropy[2] * 1.3)
    assert objects.level[0] == sotif.uncertainty_level(objects.penalized_entropy[0])
    assert objects.label_names() == ["0", "1", "0", "1", "0"]


def test_representative_mean_versus_seed():
    seed = member(0, [[0, 0, 10, 10]], [0], [0.9])
    near = member(1, [[0, 0, 10, 10.5]], [0], [0.9])      # IoU 0.952 with the seed
    far = member(2, [[0, 0, 10, 10.7]], [0], [0.9])       # 0.935 with the seed, 0.958 with the mean
    assert sotif.bsas_excl([seed, near, far], representative="mean").shape[0] == 1
    assert sotif.bsas_excl([seed, near, far], representative="seed").shape[0] == 2


def test_assignment_first_versus_best():
    two = member(0, [[0, 0, 10, 10], [0, 0, 10, 10.4]], [0, 0], [0.9, 0.8])
    box = member(1, [[0, 0, 10, 10.35]], [0], [0.9])      # IoU 0.966 with the first, 0.995 with the second
    np.testing.assert_array_equal(sotif.bsas_excl([two, box], assignment="first")[:, 1], [0, -1])
    np.testing.assert_array_equal(sotif.bsas_excl([two, box], assignment="best")[:, 1], [-1, 0])


def test_affinity_threshold_is_configurable():
    a = member(0, [[0, 0, 10, 10]], [0], [0.9])
    b = member(1, [[0, 0, 10, 12]], [0], [0.9])           # IoU 0.833
    assert len(sotif.merge_members([a, b])) == 2
    assert len(sotif.merge_members([a, b], affinity_threshold=0.8)) == 1


def test_three_sigma_boxes_by_hand():
    inner, outer = three_sigma_boxes(np.array([[10, 10, 20, 20]]), np.array([[1, 1, 1, 1]]))
    np.testing.assert_allclose(outer, [[7, 7, 23, 23]])
    np.testing.assert_allclose(inner, [[13, 13, 17, 17]])
    inner, outer = three_sigma_boxes(np.array([[10, 10, 20, 20]]), np.array([[2, 0, 2, 0]]))
    np.testing.assert_allclose(outer, [[4, 10, 26, 20]])
    np.testing.assert_allclose(inner, [[15, 10, 15, 20]])   # 3σ crosses the centre on x: collapsed


def test_empty_members():
    objects = sotif.merge_members([MemberDetections.empty(11, t) for t in range(5)])
    assert len(objects) == 0 and objects.member_index.shape == (0, 5)
    one = member(1, [[0, 0, 5, 5]], [2], [0.7], num_classes=11)
    objects = sotif.merge_members([MemberDetections.empty(11, 0), one])
    np.testing.assert_array_equal(objects.member_index, [[-1, 0]])


def test_members_with_different_class_counts_are_named():
    with pytest.raises(sotif.InputError, match="member 1"):
        sotif.merge_members([MemberDetections.empty(11, 0), MemberDetections.empty(80, 1)])


@pytest.mark.parametrize("boxes,probs,match", [
    ([[0, 0, np.nan, 1]], [[0.5]], "NaN"),
    ([[0, 0, 1, 1]], [[np.inf]], "NaN or inf"),
    ([[0, 0, 1, 1]], [[1.2]], "outside"),
    ([[0, 0, 1, 1]], [[-0.1]], "outside"),
])
def test_invalid_member_values_name_the_member(boxes, probs, match):
    with pytest.raises(sotif.InputError, match=match) as info:
        MemberDetections(np.array(boxes), np.array(probs), 3, name="member 3 (m.onnx)")
    assert "member 3 (m.onnx)" in str(info.value)


@st.composite
def ensembles(draw):
    t = draw(st.integers(1, 5))
    c = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    centres = rng.uniform(0, 100, size=(draw(st.integers(0, 6)), 2))
    members = []
    for i in range(t):
        n = draw(st.integers(0, 8))
        picks = rng.integers(0, max(len(centres), 1), n)
        base = centres[picks] if len(centres) else rng.uniform(0, 100, (n, 2))
        xy = base + rng.normal(0, draw(st.sampled_from([0.0, 0.05, 2.0])), (n, 2))
        wh = rng.uniform(5, 20, (n, 2))
        members.append(MemberDetections(np.concatenate([xy, xy + wh], axis=1), rng.random((n, c)), i))
    return members


@settings(max_examples=150, deadline=None)
@given(ensembles(), st.sampled_from(["mean", "seed"]), st.sampled_from(["first", "best"]),
       st.sampled_from([0.3, 0.95]))
def test_every_box_lands_in_exactly_one_cluster(members, representative, assignment, theta):
    index = sotif.bsas_excl(members, theta, representative, assignment)
    assert index.shape[1] == len(members)
    for t, m in enumerate(members):
        rows = index[:, t]
        assert sorted(rows[rows >= 0].tolist()) == list(range(len(m)))
    # one slot per member per cluster, and every cluster holds at least one box
    assert (index >= 0).any(axis=1).all()
    for k in range(index.shape[0]):
        labels = {int(members[t].labels[r]) for t, r in enumerate(index[k]) if r >= 0}
        assert len(labels) == 1


@settings(max_examples=100, deadline=None)
@given(ensembles(), st.integers(2, 6))
def test_identical_members_agree_completely(members, copies):
    single = members[0]
    clones = [MemberDetections(single.boxes, single.probs, t) for t in range(copies)]
    objects = sotif.merge_members(clones, affinity_threshold=0.95)
    # NMS-free input may hold near-duplicate boxes; each clone's box still finds its twin.
    assert (objects.detected == copies).all()
    np.testing.assert_allclose(objects.box_std, 0.0, atol=1e-9)
    rows = objects.member_index[:, 0]
    np.testing.assert_allclose(objects.entropy, sotif.sotif_entropy(single.probs[rows]).reshape(-1), atol=1e-9)
    np.testing.assert_allclose(objects.penalized_entropy, objects.entropy)

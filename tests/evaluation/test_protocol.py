"""The protocol on hand-built frames whose every count was worked out by hand (see comments)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sotif.evaluation.protocol import (
    CELLS,
    CORRECT,
    GHOST,
    MISCLASSIFIED,
    MISS,
    MatchRule,
    Results,
    auroc,
    count_cells,
    entropy_auroc,
    frame_results,
    indicators,
    match_frame,
    set_sizes,
    sweep_cells,
)

CAR, PERSON, TRUCK = 0, 6, 2


def _box(x):
    return [x, 0, x + 10, 10]


# Ground truth: g0 car easy, g1 car hard, g2 person easy, g3 person hard (missed),
#               g4 car easy (missed), g5 truck easy.
GT_BOXES = np.array([_box(0), _box(20), _box(40), _box(60), _box(80), _box(100)], float)
GT_LABELS = np.array([CAR, CAR, PERSON, PERSON, CAR, TRUCK])
GT_KEY = np.array([0, 1, 0, 1, 0, 0], bool)
# Objects by descending confidence:                      E*    result (θ_lm 1.2, θ_mh 1.6)
OBJECTS = [
    (_box(0), CAR, 0.9, 0.5),               # o0 on g0          A E C
    (_box(20), CAR, 0.8, 2.0),              # o1 on g1          A H U(high)
    (_box(40), CAR, 0.7, 1.3),              # o2 on g2, wrong   I E U(medium)
    ([200, 200, 210, 210], PERSON, 0.6, 0.1),  # o3 ghost       I E C
    (_box(0), CAR, 0.5, 1.7),               # o4 g0 taken: ghost I E U(high)
    (_box(100), TRUCK, 0.4, 1.4),           # o5 on g5          A E U(medium)
]
# Misses: g3 -> I H C, g4 -> I E C.


def _results(rule=MatchRule(), objects=OBJECTS, gt=(GT_BOXES, GT_LABELS, GT_KEY)):
    boxes = np.array([o[0] for o in objects], float).reshape(-1, 4)
    return frame_results(0, *gt, boxes, [o[1] for o in objects], [o[2] for o in objects],
                         [o[3] for o in objects], rule)


def test_outcomes_of_the_hand_built_frame():
    r = _results()
    assert r.outcome.tolist() == [CORRECT, CORRECT, MISCLASSIFIED, GHOST, GHOST, CORRECT, MISS, MISS]
    assert r.gt.tolist() == [0, 1, 2, -1, -1, 5, 3, 4]
    assert r.hard.tolist() == [False, True, False, False, False, False, True, False]
    assert r.levels((1.2, 1.6)).tolist() == [0, 2, 1, 0, 2, 1, -1, -1]


def test_indicators_warned_medium_and_high():
    r = _results()
    cells = count_cells(r, MatchRule().warn_threshold((1.2, 1.6)))
    assert cells == {"A_U_E": 1, "A_U_H": 1, "A_C_E": 1, "A_C_H": 0,
                     "I_U_E": 2, "I_U_H": 0, "I_C_E": 2, "I_C_H": 1}
    sizes = set_sizes(cells)
    assert (sizes["I"], sizes["A"], sizes["U"], sizes["C"], sizes["E"], sizes["H"]) == (5, 3, 4, 4, 6, 2)
    values, reasons = indicators(cells)
    assert reasons == {}
    assert values["ACR"] == pytest.approx(2 / 5)           # |I∩U| / |I|
    assert values["FAR"] == pytest.approx(1 / 4)           # |A∩U∩E| / |U|
    assert values["CQS"] == pytest.approx((1 + 2 + 1) / 8)  # (|A∩C| + |I∩U| + |A∩U∩H|) / (|I| + |A|)
    assert values["UQS"] == pytest.approx((2 / 5) / (1 / 3))


def test_indicators_warned_high_only():
    rule = MatchRule(warn="high")
    cells = count_cells(_results(rule), rule.warn_threshold((1.2, 1.6)))
    # U = {o1 (A H), o4 (I E)}
    assert cells == {"A_U_E": 0, "A_U_H": 1, "A_C_E": 2, "A_C_H": 0,
                     "I_U_E": 1, "I_U_H": 0, "I_C_E": 3, "I_C_H": 1}
    values, reasons = indicators(cells)
    assert values["ACR"] == pytest.approx(1 / 5)
    assert values["FAR"] == 0.0
    assert values["CQS"] == pytest.approx((2 + 1 + 1) / 8)
    assert values["UQS"] is None and "unbounded" in reasons["UQS"]


def test_misses_ignored():
    r = _results(MatchRule(misses="ignore"))
    assert len(r) == 6 and MISS not in r.outcome
    values, _ = indicators(count_cells(r, 1.2))
    assert values["ACR"] == pytest.approx(2 / 3)
    assert values["CQS"] == pytest.approx(4 / 6)


def test_auroc_by_hand():
    # positives (I): 1.3, 0.1, 1.7; negatives (A): 0.5, 2.0, 1.4 -> 1 + 0 + 2 of 9 pairs ordered.
    value, reason = entropy_auroc(_results())
    assert value == pytest.approx(3 / 9) and reason is None


def test_empty_sets_are_null_with_reasons():
    empty = _results(objects=[], gt=(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0, bool)))
    assert len(empty) == 0
    values, reasons = indicators(count_cells(empty, 1.2))
    assert values == {"ACR": None, "FAR": None, "CQS": None, "UQS": None}
    assert reasons["ACR"].startswith("no inaccurate") and reasons["FAR"].startswith("no warned")
    assert reasons["CQS"].startswith("no results")
    assert entropy_auroc(empty) == (None, "no inaccurate results with an entropy")

    all_right = _results(objects=[(_box(0), CAR, 0.9, 0.2)],
                         gt=(GT_BOXES[:1], GT_LABELS[:1], GT_KEY[:1]))
    values, reasons = indicators(count_cells(all_right, 1.2))
    assert values["CQS"] == 1.0 and values["ACR"] is None and values["FAR"] is None
    assert set(reasons) == {"ACR", "FAR", "UQS"}
    assert Results.concatenate([]).frame.shape == (0,)

    only_ghosts = _results(objects=[(_box(0), CAR, 0.9, 3.0)],
                           gt=(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0, bool)))
    values, reasons = indicators(count_cells(only_ghosts, 1.2))
    assert values["ACR"] == 1.0 and values["FAR"] == 0.0 and values["CQS"] == 1.0
    assert reasons == {"UQS": "no accurate results (|A| = 0)"}
    assert entropy_auroc(only_ghosts) == (None, "no accurate results")


def test_matching_prefers_own_class_then_any():
    gt_boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10]], float)
    # The object overlaps the truck (IoU 1.0) more than the car (IoU 9/11) but is a car.
    match = match_frame(gt_boxes, np.array([TRUCK, CAR]), np.array([[1, 0, 11, 10]], float) - [1, 0, 1, 0],
                        np.array([CAR]), np.array([0.9]))
    assert match.tolist() == [1]
    # No car there: it takes the truck and is misclassified.
    assert match_frame(gt_boxes[:1], np.array([TRUCK]), gt_boxes[:1], np.array([CAR]), np.array([0.9])).tolist() == [0]
    # Below the IoU threshold nothing matches; a higher threshold rejects IoU 9/11.
    assert match_frame(gt_boxes[1:], np.array([CAR]), gt_boxes[:1], np.array([CAR]), np.array([0.9]),
                       iou_threshold=0.85).tolist() == [-1]
    # Greedy by confidence: the more confident object gets the single ground truth.
    two = match_frame(gt_boxes[:1], np.array([CAR]), np.array([[0, 0, 10, 9], [0, 0, 10, 10]], float),
                      np.array([CAR, CAR]), np.array([0.3, 0.8]))
    assert two.tolist() == [-1, 0]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans(), st.floats(0, 5)), max_size=30),
       st.lists(st.floats(0, 5), min_size=1, max_size=6))
def test_sweep_equals_direct_counting(rows, thresholds):
    n = len(rows)
    r = Results(np.zeros(n, int), np.arange(n), np.zeros(n, int),
                np.array([CORRECT if a else GHOST for a, _, _ in rows], int).reshape(-1),
                np.array([h for _, h, _ in rows], bool).reshape(-1), np.array([s for *_, s in rows]).reshape(-1),
                np.zeros(n, int), np.zeros(n, int), np.zeros(n))
    swept = sweep_cells(r, thresholds)
    for k, t in enumerate(thresholds):
        warned = r.score >= t
        for cell in CELLS:
            a, u, d = cell.split("_")
            mask = (r.accurate if a == "A" else ~r.accurate) & (warned if u == "U" else ~warned) \
                & (r.hard if d == "H" else ~r.hard)
            assert swept[cell][k] == mask.sum()


def test_auroc_of_two_samples_is_the_mann_whitney_statistic():
    from scipy.stats import mannwhitneyu

    assert auroc([3.0, 4.0], [1.0, 2.0]) == 1.0 and auroc([1.0, 2.0], [3.0, 4.0]) == 0.0
    assert auroc([1.0], [1.0]) == 0.5  # a tie counts one half
    assert auroc([], [1.0]) is None and auroc([1.0], np.zeros(0)) is None
    rng = np.random.default_rng(0)
    positive, negative = rng.integers(0, 6, 40).astype(float), rng.integers(0, 5, 25).astype(float)  # many ties
    u = mannwhitneyu(positive, negative, alternative="two-sided").statistic
    assert auroc(positive, negative) == pytest.approx(u / (40 * 25), abs=1e-12)
    # The results' AUROC is this one over E* of the inaccurate vs the accurate results.
    r = _results()
    scored = r.scored
    value, _ = entropy_auroc(r)
    assert value == round(auroc(r.score[scored & ~r.accurate], r.score[scored & r.accurate]), 6)

"""The risk scores beyond eq 4 (sotif.quantify.scores), worked by hand, and how objects carry them."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sotif.data.records import JsonlWriter, frame_record, read_detections
from sotif.errors import InputError
from sotif.perception.ensemble import PostprocessConfig
from sotif.quantify.merge import merge_members
from sotif.quantify.scores import (
    LEARNED_FEATURES,
    SCORE_NAMES,
    SCORES,
    LogisticScore,
    confidence_score,
    learned_features,
    risk_score,
)
from sotif.quantify.types import (
    LEVEL_MEANINGS,
    LEVEL_NAMES,
    EnsembleObjects,
    MemberDetections,
    rounded,
    three_sigma_boxes,
)


def h(p):
    """The binary entropy of eq 3's terms."""
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


BOX = [[0.0, 0.0, 10.0, 10.0]]
SURE, UNSURE = [0.9, 0.1], [0.5, 0.1]


def _members(vectors, total):
    """``total`` members; the first ones detect BOX with ``vectors``, the rest see nothing."""
    classes = len(vectors[0])
    return [MemberDetections(np.array(BOX), np.array([vectors[t]]), t) if t < len(vectors)
            else MemberDetections.empty(classes, t) for t in range(total)]


def test_mutual_information_worked_by_hand():
    # Both of T = 2 members: p̄ = [0.7, 0.1]; E(p̄) = H(.7) + H(.1); members' E: H(.9)+H(.1), H(.5)+H(.1).
    mean_member = ((h(0.9) + h(0.1)) + (h(0.5) + h(0.1))) / 2
    expected = h(0.7) + h(0.1) - mean_member
    assert expected == pytest.approx(0.101749, abs=1e-6)
    objects = merge_members(_members([SURE, UNSURE], 2))
    assert objects.member_entropy[0] == pytest.approx(mean_member)
    assert objects.scores["epistemic"][0] == pytest.approx(expected)


def test_absent_members_predict_nothing():
    # The same two detections in an ensemble of T = 4: two members predict the zero vector.
    # MI = E((2/4)·[0.7, 0.1]) − (2/4)·mean member E = H(.35) + H(.05) − ½·mean member E.
    mean_member = ((h(0.9) + h(0.1)) + (h(0.5) + h(0.1))) / 2
    objects = merge_members(_members([SURE, UNSURE], 4))
    assert objects.scores["epistemic"][0] == pytest.approx(h(0.35) + h(0.05) - mean_member / 2)
    assert objects.scores["epistemic"][0] == pytest.approx(0.428863, abs=1e-6)
    # A lone confident detection is a disagreement too: without the absent members its MI would be 0.
    lone = merge_members(_members([SURE], 2))
    assert lone.scores["epistemic"][0] == pytest.approx(h(0.45) + h(0.05) - (h(0.9) + h(0.1)) / 2)
    assert merge_members(_members([SURE], 1)).scores["epistemic"][0] == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(0, 4), st.lists(st.floats(0.0, 1.0), min_size=15, max_size=15))
def test_mutual_information_is_never_negative_and_zero_for_agreeing_members(detecting, absent, values):
    vectors = np.array(values).reshape(5, 3)[:detecting]
    objects = merge_members(_members(list(vectors), detecting + absent))  # members of other labels split
    assert (objects.scores["epistemic"] >= 0.0).all()
    same = merge_members(_members([vectors[0]] * detecting, detecting))
    assert same.scores["epistemic"][0] == pytest.approx(0.0, abs=1e-9)


def test_confidence_score_and_the_registry():
    assert confidence_score(np.array([[0.2, 0.7], [0.95, 0.1]])) == pytest.approx([0.3, 0.05])
    assert SCORE_NAMES == ("sotif", "epistemic", "confidence", "learned")
    for spec in SCORES.values():
        assert spec.validate_thresholds(spec.default_thresholds) == spec.default_thresholds
    with pytest.raises(InputError, match="unknown risk score 'entropy'; choose one of sotif, epistemic"):
        risk_score("entropy")
    with pytest.raises(ValueError, match=r"outside the confidence score's range \[0, 1\]; its defaults are 0.5, 0.7"):
        risk_score("confidence").validate_thresholds((1.2, 1.6))
    with pytest.raises(ValueError, match="outside the sotif score's range"):
        risk_score("sotif").validate_thresholds((-0.5, 1.6))
    assert risk_score("sotif").validate_thresholds((2.0, 30.0)) == (2.0, 30.0)  # unbounded above


def test_levels_follow_the_selected_score():
    members = _members([SURE, UNSURE], 2)
    paper = merge_members(members)                                      # E* = E(p̄) = 0.936 < 1.2
    by_confidence = merge_members(members, score="confidence", thresholds=(0.2, 0.5))  # 1 − 0.7 = 0.3
    assert paper.level.tolist() == [0] and by_confidence.level.tolist() == [1]
    assert by_confidence.risk == pytest.approx([0.3]) and by_confidence.score == "confidence"
    # Selecting a score changes the level only: every other value is the paper's.
    for name in ("boxes", "box_std", "probs", "detected", "entropy", "penalized_entropy", "member_entropy"):
        np.testing.assert_array_equal(getattr(paper, name), getattr(by_confidence, name), err_msg=name)
    with pytest.raises(InputError, match="outside the confidence score's range"):
        merge_members(members, score="confidence")
    with pytest.raises(InputError, match="needs a fitted model"):
        merge_members(members, score="learned", thresholds=(0.5, 0.7))


def test_postprocess_config_checks_the_score():
    assert PostprocessConfig(score="confidence", thresholds=(0.4, 0.6)).score == "confidence"
    with pytest.raises(InputError, match="outside the confidence score's range"):
        PostprocessConfig(score="confidence")
    with pytest.raises(InputError, match="needs its fitted model"):
        PostprocessConfig(score="learned", thresholds=(0.5, 0.7))
    with pytest.raises(InputError, match="unknown risk score"):
        PostprocessConfig(score="nope")


def _unit_model(weight_index=0, bias=0.0):
    weights = [0.0] * len(LEARNED_FEATURES)
    weights[weight_index] = 1.0
    return LogisticScore((0.0,) * 6, (1.0,) * 6, tuple(weights), bias)


def test_learned_features_and_the_logistic_model_by_hand():
    objects = EnsembleObjects(np.array([[0.0, 0.0, 20.0, 5.0]]), np.ones((1, 4)), np.array([[0.6, 0.1]]),
                              np.array([2]), 4, np.array([1.5]), np.array([1.8]), np.zeros(1, int),
                              np.array([[0, 0, -1, -1]]), member_entropy=np.array([1.2]))
    features = learned_features(objects)[0]
    # E_pe 1.5; MI = E(½·[0.6, 0.1]) − ½·1.2; 1 − 0.6; d/T = ½; σ 1 over √(20·5) = 10; ln 10.
    expected = [1.5, h(0.3) + h(0.05) - 0.6, 0.4, 0.5, 0.1, math.log(10.0)]
    np.testing.assert_allclose(features, expected)
    assert _unit_model()(features[None])[0] == pytest.approx(1 / (1 + math.exp(-1.5)))
    model = LogisticScore((1.0,) * 6, (2.0,) * 6, (1.0, -1.0, 0.5, 0.0, 0.0, 0.0), -0.25)
    z = (features - 1.0) / 2.0
    assert model(features[None])[0] == pytest.approx(1 / (1 + math.exp(-(z[0] - z[1] + 0.5 * z[2] - 0.25))))
    assert LogisticScore.from_json(json.loads(json.dumps(model.to_json()))) == model
    with pytest.raises(InputError, match="over the features"):
        LogisticScore.from_json({**model.to_json(), "features": ["entropy"]}, source="t.json")
    with pytest.raises(InputError, match="malformed learned score"):
        LogisticScore.from_json({**model.to_json(), "weights": [1.0]}, source="t.json")
    with pytest.raises(InputError, match="expected a learned score"):
        LogisticScore.from_json([1, 2], source="t.json")


def test_merge_applies_the_learned_model():
    members = _members([SURE, UNSURE], 2)
    objects = merge_members(members, score="learned", thresholds=(0.5, 0.9), learned=_unit_model())
    # The model is σ(E_pe): E_pe = H(.7) + H(.1) = 0.936 → 0.718, medium.
    assert objects.scores["learned"][0] == pytest.approx(1 / (1 + math.exp(-(h(0.7) + h(0.1)))))
    assert objects.level.tolist() == [1]
    assert objects.select([0]).scores["learned"] == pytest.approx(objects.scores["learned"])


def test_every_object_in_detections_jsonl_carries_all_scores(tmp_path):
    objects = merge_members(_members([SURE, UNSURE], 3), score="learned", thresholds=(0.5, 0.9),
                            learned=_unit_model(), class_names=("car", "person"))
    path = tmp_path / "detections.jsonl"
    with JsonlWriter(path) as writer:
        writer.write(frame_record("a.jpg", 0, 20, 20, objects))
    line = json.loads(path.read_text())
    assert line["score"] == "learned" and set(line["objects"][0]["scores"]) == set(SCORE_NAMES)
    back = next(read_detections(path)).objects
    assert back.score == "learned"
    for name in SCORE_NAMES:
        assert back.scores[name] == pytest.approx(objects.scores[name], abs=1e-6), name


def test_old_detections_without_scores_still_read(tmp_path):
    objects = merge_members(_members([SURE, UNSURE], 3), class_names=("car", "person"))
    record = frame_record("a.jpg", 0, 20, 20, objects)
    del record["score"]
    for obj in record["objects"]:
        del obj["scores"], obj["member_entropy"]
    path = tmp_path / "old.jsonl"
    path.write_text(json.dumps(record) + "\n")
    back = next(read_detections(path)).objects
    # What the stored fields give is recomputed; the rest is missing, and an error only if selected.
    assert set(back.scores) == {"sotif", "confidence"} and back.score == "sotif"
    assert back.scores["confidence"] == pytest.approx(objects.scores["confidence"], abs=1e-6)
    with pytest.raises(InputError, match="no 'epistemic' score .*members' entropies"):
        _ = EnsembleObjects.from_records(record["objects"], 3, ("car", "person"), score="epistemic").risk
    path.write_text(json.dumps({**record, "score": "bogus"}) + "\n")
    with pytest.raises(InputError, match=r"old.jsonl:1: unknown risk score 'bogus'"):
        next(read_detections(path))


@pytest.mark.parametrize("with_member_entropy", [True, False])
def test_records_round_every_value_as_the_builtin_round(with_member_entropy):
    """records() rounds in array passes; each value must be round(float(v), digits) of its field,
    on values next to a decimal half above all (where np.round alone gives the other neighbour)."""
    rng = np.random.default_rng(3)
    m, c = 40, 3
    near_half = (rng.integers(0, 10 ** 6, (m, 4)) + 0.5) / 1000.0
    boxes = np.sort(np.concatenate([near_half[:, :2], near_half[:, 2:] + 50.0], axis=1), axis=1)
    std = np.nextafter((rng.integers(0, 5000, (m, 4)) + 0.5) / 1000.0, np.inf)
    probs = np.nextafter((rng.integers(0, 10 ** 6, (m, c)) + 0.5) / 1e6, -np.inf)
    entropy, pen = rng.uniform(0, 2, m), (rng.integers(0, 2 * 10 ** 6, m) + 0.5) / 1e6
    objects = EnsembleObjects(boxes, std, probs, rng.integers(1, 6, m), 5, entropy, pen, rng.integers(0, 3, m),
                              rng.integers(-1, 3, (m, 5)), ("person", "car", "bus"),
                              member_entropy=rng.uniform(0, 1, m) if with_member_entropy else None)
    inner, outer = three_sigma_boxes(boxes, std)
    scores = objects.scores

    def r(values, digits):
        return [round(float(v), digits) for v in values]

    records = objects.records()
    assert len(records) == m
    assert np.round(np.concatenate([boxes, std], axis=1), 3).tolist() != [r(row, 3) for row in
                                                                           np.concatenate([boxes, std], axis=1)]
    for i, rec in enumerate(records):
        label = int(np.argmax(probs[i]))
        assert rec == {"box": r(boxes[i], 3), "box_std": r(std[i], 3), "inner_box": r(inner[i], 3),
                       "outer_box": r(outer[i], 3), "probs": r(probs[i], 6), "label": label,
                       "class": ("person", "car", "bus")[label], "confidence": round(float(probs[i].max()), 6),
                       "detected": int(objects.detected[i]), "members": 5, "entropy": round(float(entropy[i]), 6),
                       "penalized_entropy": round(float(pen[i]), 6), "level": int(objects.level[i]),
                       "level_name": LEVEL_NAMES[int(objects.level[i])],
                       "level_meaning": LEVEL_MEANINGS[int(objects.level[i])],
                       "member_index": [int(v) for v in objects.member_index[i]],
                       **({"member_entropy": round(float(objects.member_entropy[i]), 6)} if with_member_entropy
                          else {}),
                       "scores": {name: round(float(values[i]), 6) for name, values in scores.items()}}
        assert list(rec) == list(records[0])   # the same key order for every object


def _builtin(values, digits):
    return [round(float(v), digits) for v in values]


@pytest.mark.parametrize("digits", [1, 2, 3, 4, 6])
def test_rounded_is_the_builtin_round_to_the_bit(digits):
    """np.round alone differs from round() on values next to a decimal half (it rounds v·10^d,
    whose product may cross the half); rounded() must not, on those above all."""
    rng = np.random.default_rng(digits)
    halves = (rng.integers(-10 ** 7, 10 ** 7, 20_000) + 0.5) / 10.0 ** digits
    values = np.concatenate([rng.uniform(-2000, 2000, 20_000), rng.uniform(-1, 1, 20_000), halves,
                             np.nextafter(halves, np.inf), np.nextafter(halves, -np.inf),
                             rng.integers(-4096, 4096, 2_000) / 64.0,     # exact binary halves
                             [0.0, -0.0, -1e-9, np.inf, -np.inf, 1e300, -1e300, 5e-324, 2.675, 1.0005, 0.0035]])
    assert np.round(values, digits).tolist() != _builtin(values, digits)   # the cases are there
    got, want = rounded(values, digits), _builtin(values, digits)
    assert got == want
    assert np.signbit(got).tolist() == np.signbit(want).tolist()
    assert all(type(v) is float for v in got)
    nan = rounded([np.nan], digits)[0]
    assert nan != nan


def test_rounded_keeps_the_shape_as_nested_lists():
    values = np.arange(12, dtype=np.float64).reshape(2, 3, 2) / 7
    assert rounded(values, 3) == [[[round(float(v), 3) for v in row] for row in block] for block in values]
    assert rounded(np.zeros((0, 4)), 3) == []

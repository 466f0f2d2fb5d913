"""Member calibration as the ensemble applies it: a monotone map per class column, before NMS, and
its record in the manifest (round trip, and bad records named by file and key)."""

import json

import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.data.manifest import EnsembleManifest, MemberEntry, load_manifest
from sotif.errors import InputError
from sotif.perception.calibration import ColumnCalibration, MemberCalibration, ScoreMap
from sotif.perception.ensemble import Ensemble, builtin_manifest_path

IMAGE = np.zeros((64, 64, 3), np.uint8)
IDENTITY = {"score": [0.0, 1.0], "probability": [0.0, 1.0]}
# Halves every score up to 0.4, then rises to 0.9 at 1.
HALVING = {"score": [0.0, 0.4, 1.0], "probability": [0.0, 0.2, 0.9]}


@pytest.fixture
def model(tmp_path):
    """Three candidates: raw winners 0.9 (person), 0.3 (car) and 0.2 (person)."""
    head = ultralytics_head(np.array([[16.0, 16.0, 10.0, 10.0], [48, 48, 10, 10], [16, 48, 10, 10]]),
                            np.array([[0.05, 0.9], [0.3, 0.0], [0.0, 0.2]]))
    return constant_head_model(tmp_path / "m.onnx", head, metadata={"names": "{0: 'car', 1: 'person'}"})


def write_manifest(tmp_path, model, calibration, name="ensemble.json"):
    entry = MemberEntry(model.name, calibration=calibration)
    return EnsembleManifest(classes=["car", "person"], members=[entry]).save(tmp_path / name)


def test_a_score_map_interpolates_and_inverts():
    m = ScoreMap.from_json(HALVING)
    np.testing.assert_allclose(m(np.array([0.0, 0.2, 0.4, 0.7, 1.0])), [0.0, 0.1, 0.2, 0.55, 0.9])
    assert m.lowest_score_reaching(0.55) == pytest.approx(0.7)
    assert m.lowest_score_reaching(0.0) == 0.0 and m.lowest_score_reaching(0.95) == float("inf")
    assert m.to_json() == HALVING


def test_every_column_goes_through_its_own_map_or_the_pooled_one():
    calibration = ColumnCalibration(ScoreMap.from_json(HALVING), {1: ScoreMap.from_json(IDENTITY)}, 2)
    probs = np.array([[0.2, 0.2], [0.7, 0.05]])
    np.testing.assert_allclose(calibration.apply(probs), [[0.1, 0.2], [0.55, 0.05]])
    assert probs[0, 0] == 0.2                                     # a pure function: its input is untouched
    # The floor is the lowest raw score any column needs: the identity map reaches 0.25 at 0.25.
    assert calibration.raw_floor(0.25) == pytest.approx(0.25)
    pooled_only = ColumnCalibration(ScoreMap.from_json(HALVING), {}, 2)
    assert pooled_only.raw_floor(0.25) == pytest.approx(0.4 + 0.05 / 0.7 * 0.6)


def test_without_a_calibration_nothing_changes(tmp_path, model):
    plain = write_manifest(tmp_path, model, {})
    identity = write_manifest(tmp_path, model, {"pooled": IDENTITY}, "identity.json")
    assert "calibration" not in json.loads(plain.read_text())["members"][0]    # older manifests read the same
    with Ensemble.from_manifest(plain) as a, Ensemble.from_manifest(identity) as b:
        assert a.calibrations == [None]
        one, two = a(IMAGE), b(IMAGE)
    np.testing.assert_allclose(one.probs, two.probs)
    np.testing.assert_allclose(one.boxes, two.boxes)
    assert len(one) == 2                                          # 0.9 and 0.3 pass 0.25, 0.2 does not


def test_the_shipped_builtin_manifest_has_no_calibration():
    with Ensemble.from_manifest(builtin_manifest_path()) as ensemble:
        assert ensemble.calibrations == [None] * len(ensemble)


def test_calibration_comes_before_the_confidence_threshold_and_nms(tmp_path, model):
    path = write_manifest(tmp_path, model, {"pooled": HALVING, "classes": {"person": {
        "score": [0.0, 0.1, 1.0], "probability": [0.0, 0.5, 0.6]}}})
    with Ensemble.from_manifest(path) as ensemble:
        member = ensemble.member_detections(IMAGE)[0]
    # person 0.9 → 0.5889 and 0.2 → 0.5111 (its own map lifts it above 0.25, so the raw floor must
    # not drop it); car 0.3 → 0.15 (pooled) falls below the threshold.
    order = np.argsort(member.boxes[:, 0] + member.boxes[:, 1])
    np.testing.assert_allclose(member.probs[order], [[0.025, 0.6 - 0.1 / 0.9 * 0.1], [0.0, 0.5 + 0.1 / 0.9 * 0.1]])
    np.testing.assert_allclose(member.boxes[order][:, :2], [[11, 11], [11, 43]])


def test_a_calibrated_manifest_round_trips(tmp_path, model):
    record = {"method": "isotonic", "pooled": HALVING, "classes": {"person": IDENTITY},
              "fit": {"frames": 3}, "ece": {"before": 0.2, "after": 0.1}}
    path = write_manifest(tmp_path, model, record)
    again = load_manifest(path)
    assert again.members[0].calibration == record
    assert load_manifest(again.save(tmp_path / "again.json")).to_json() == again.to_json()


def test_a_manifest_saved_elsewhere_still_finds_its_members(tmp_path, model):
    path = write_manifest(tmp_path, model, {"pooled": IDENTITY})
    (tmp_path / "elsewhere").mkdir()
    moved = load_manifest(load_manifest(path).save(tmp_path / "elsewhere" / "ensemble.json"), allow_outside_paths=True)
    assert moved.member_paths() == [model.resolve()] and moved.members[0].onnx == "../m.onnx"


@pytest.mark.parametrize("record, key, message", [
    ([1, 2], "members[0].calibration", "must be an object"),
    ({"pooled": IDENTITY, "temperature": 2}, "members[0].calibration.temperature", "unknown calibration key"),
    ({"classes": {}}, "members[0].calibration.pooled", "is missing"),
    ({"pooled": {"score": [0, 1]}}, "members[0].calibration.pooled", "exactly the lists"),
    ({"pooled": {"score": [0, 1], "probability": [0, "1"]}}, "members[0].calibration.pooled.probability",
     "list of numbers"),
    ({"pooled": {"score": [0, 1], "probability": [0, 1.5]}}, "members[0].calibration.pooled.probability",
     "must lie in"),
    ({"pooled": {"score": [0, 0.5, 1], "probability": [0, 1]}}, "members[0].calibration.pooled", "one length"),
    ({"pooled": {"score": [0.1, 1], "probability": [0, 1]}}, "members[0].calibration.pooled.score",
     "rise strictly from 0 to 1"),
    ({"pooled": {"score": [0, 0.5, 0.5, 1], "probability": [0, 0.1, 0.2, 1]}},
     "members[0].calibration.pooled.score", "rise strictly"),
    ({"pooled": {"score": [0, 0.5, 1], "probability": [0, 0.6, 0.4]}},
     "members[0].calibration.pooled.probability", "never fall"),
    ({"pooled": IDENTITY, "classes": [IDENTITY]}, "members[0].calibration.classes", "class name"),
    ({"pooled": IDENTITY, "classes": {"car": {"score": [1, 0], "probability": [0, 1]}}},
     "members[0].calibration.classes.car.score", "rise strictly"),
    ({"pooled": IDENTITY, "ece": 0.1}, "members[0].calibration.ece", "must be an object"),
])
def test_a_bad_calibration_record_names_the_file_and_the_key(tmp_path, model, record, key, message):
    path = tmp_path / "ensemble.json"
    path.write_text(json.dumps({"format": "sotif-ensemble/1", "classes": ["car", "person"],
                                "members": [{"onnx": "m.onnx", "calibration": record}]}))
    with pytest.raises(InputError, match=message) as err:
        load_manifest(path)
    assert str(err.value).startswith(f"{path}: {key}")


def test_a_class_the_member_lacks_is_named_when_the_ensemble_opens(tmp_path, model):
    path = write_manifest(tmp_path, model, {"pooled": IDENTITY, "classes": {"zebra": IDENTITY}})
    with pytest.raises(InputError, match=r"members\[0\]\.calibration\.classes\.zebra: the member has no class") as err:
        Ensemble.from_manifest(path)
    assert str(path) in str(err.value)


def test_a_calibration_is_read_from_its_record():
    assert MemberCalibration.from_record({}) is None
    calibration = MemberCalibration.from_record({"pooled": HALVING, "classes": {"person": IDENTITY}})
    columns = calibration.columns(("car", "person"))
    assert list(columns.own) == [1] and columns.num_classes == 2


def test_the_shipped_coco_mixed_members_are_calibrated_on_coco128_not_pesotif():
    from sotif.perception.ensemble import shipped_manifest_path

    manifest = load_manifest(shipped_manifest_path("coco-mixed"))
    card = (manifest.path.parent / "README.md").read_text(encoding="utf-8")
    for entry in manifest.members:
        record = entry.calibration
        assert record["method"] == "isotonic" and record["fit"]["dataset"] == "examples/coco128.yaml"
        assert record["ece"]["after"] < record["ece"]["before"]
        assert f"{record['ece']['before']:.4f} → {record['ece']['after']:.4f}" in card
    theta = manifest.postprocess["affinity_threshold"]
    assert 0.5 <= theta < 0.95 and f"θ_aff = {theta}" in card
    with Ensemble.from_manifest(manifest) as ensemble:
        assert all(c is not None for c in ensemble.calibrations) and ensemble.config.affinity_threshold == theta

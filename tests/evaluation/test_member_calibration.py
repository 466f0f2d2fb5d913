"""Fitting member calibration and θ_aff (`sotif ensemble calibrate`): the isotonic map on scores
with a known truth, ECE, same-class matching, the θ_aff recommendation on constructed boxes, and
the command end to end on a tiny dataset, whose manifest `sotif detect` then runs."""

import json

import numpy as np
import pytest
from eval_builders import write_yolo_frame
from onnx_models import constant_head_model, ultralytics_head

from sotif.cli import main
from sotif.data.manifest import EnsembleManifest, MemberEntry, load_manifest
from sotif.evaluation.member_calibration import (
    Samples,
    affinity_pairs,
    expected_calibration_error,
    fit_member,
    isotonic_map,
    match_same_class,
    recommend_affinity,
)


def test_isotonic_map_recovers_a_known_truth_and_lowers_ece():
    rng = np.random.default_rng(0)

    def draw(n):
        scores = rng.random(n)
        return scores, rng.random(n) < scores ** 2          # overconfident: P(correct | s) = s²

    scores, correct = draw(4000)
    score_map = isotonic_map(scores, correct)
    assert score_map.score[0] == 0.0 and score_map.score[-1] == 1.0 and score_map.probability[0] == 0.0
    assert np.all(np.diff(score_map.score) > 0) and np.all(np.diff(score_map.probability) >= 0)
    grid = np.linspace(0, 1, 101)
    mapped = score_map(grid)
    assert mapped.min() >= 0.0 and mapped.max() < 1.0         # the ceiling: never certain
    inside = (grid > 0.1) & (grid < 0.9)
    assert np.abs(mapped[inside] - grid[inside] ** 2).max() < 0.1
    fresh, truth = draw(4000)
    before, after = expected_calibration_error(fresh, truth), expected_calibration_error(score_map(fresh), truth)
    assert before > 0.1 and after < 0.03


def test_isotonic_map_pools_ties_and_caps_a_perfect_top():
    score_map = isotonic_map(np.array([0.3] * 4 + [0.5] * 4 + [0.9] * 4),
                             np.array([0, 0, 0, 0, 1, 0, 1, 0, 1, 1, 1, 1], bool))
    np.testing.assert_allclose(score_map.score, [0.0, 0.3, 0.5, 0.9, 1.0])
    np.testing.assert_allclose(score_map.probability, [0.0, 0.0, 0.5, 5 / 6, 5 / 6], atol=1e-6)  # (4+1)/(4+2)


def test_expected_calibration_error_by_hand():
    # Bin [0.8, 0.867) holds 0.8 twice (one correct: gap 0.3); bin [0.2, 0.267) holds 0.2 (correct: 0.8).
    assert expected_calibration_error(np.array([0.8, 0.8, 0.2]), np.array([1, 0, 1])) == pytest.approx(
        (2 * 0.3 + 0.8) / 3)
    assert expected_calibration_error(np.zeros(0), np.zeros(0)) is None


def test_matching_takes_the_same_class_only_by_descending_score():
    gt_boxes = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    gt_labels = np.array([0, 1])
    boxes = np.array([[0, 0, 10, 10], [1, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], float)
    # Box 1 overlaps object 0 better than nothing but scores higher than box 0: it takes the object.
    match = match_same_class(gt_boxes, gt_labels, boxes, np.array([0, 0, 0, 1]), np.array([0.5, 0.9, 0.8, 0.7]))
    assert match.tolist() == [-1, 0, -1, -1]     # box 2 is over object 1 but of the wrong class


def samples_of(frame, gt, boxes, score=None, label=None):
    n = len(frame)
    return Samples(np.array(frame), np.full(n, 0.9) if score is None else np.array(score),
                   np.zeros(n, int) if label is None else np.array(label), np.array(gt), np.array(boxes, float))


def test_theta_aff_is_a_low_quantile_of_the_true_pairs():
    # Two objects in frame 0; member 0 is exact, member 1 is 2 px off in x (IoU 0.8 / 1.2 = 2/3), member
    # 2 sees only object 1, 5 px off (IoU 5 / 15 = 1/3; 7 / 13 with member 1's), and a ghost that
    # pairs with nobody.
    m0 = samples_of([0, 0], [0, 1], [[0, 0, 10, 10], [20, 0, 30, 10]])
    m1 = samples_of([0, 0], [0, 1], [[2, 0, 12, 10], [22, 0, 32, 10]])
    m2 = samples_of([0, 0], [1, -1], [[25, 0, 35, 10], [60, 0, 70, 10]])
    everything = [np.ones(2, bool)] * 3
    ious = np.sort(affinity_pairs([m0, m1, m2], everything))
    np.testing.assert_allclose(ious, [1 / 3, 7 / 13, 2 / 3, 2 / 3])
    advice = recommend_affinity(ious, quantile=0.5)
    assert advice["affinity_threshold"] == 0.60 and advice["pairs"] == 4  # median 0.603, rounded down
    assert advice["pairs_merging"]["at_recommended"] == 0.5 and advice["pairs_merging"]["at_0.95"] == 0.0
    # Only boxes the ensemble keeps count: without member 2's, only the two exact-vs-shifted pairs remain.
    kept = [np.ones(2, bool), np.ones(2, bool), np.zeros(2, bool)]
    np.testing.assert_allclose(affinity_pairs([m0, m1, m2], kept), [2 / 3, 2 / 3])
    assert recommend_affinity(np.zeros(0))["affinity_threshold"] is None


def test_a_class_gets_its_own_map_only_where_the_data_allows():
    rng = np.random.default_rng(1)
    n = 400
    label = np.r_[np.zeros(n, int), np.ones(20, int)]
    score = rng.random(n + 20)
    gt = np.where(rng.random(n + 20) < score, 0, -1)
    calibration = fit_member(samples_of(np.zeros(n + 20, int), gt, np.zeros((n + 20, 4)), score, label),
                             ("car", "person"), min_positives=30)
    assert list(calibration.classes) == ["car"]                   # person: 20 detections in all


# ------------------------------------------------------------------------------ end to end
A, B, C = (8, 8, 24, 24), (40, 40, 56, 56), (8, 40, 24, 56)   # xyxy px in a 64x64 image
FRAMES = 9


def head(shift):
    """A member that always sees A (person 0.9), B (person 0.5) and C (car 0.3), ``shift`` px right."""
    boxes = np.array([[(x0 + x1) / 2 + shift, (y0 + y1) / 2, x1 - x0, y1 - y0] for x0, y0, x1, y1 in (A, B, C)])
    return ultralytics_head(boxes, np.array([[0.01, 0.9], [0.02, 0.5], [0.3, 0.01]]))


def label_line(cls, box):
    x0, y0, x1, y1 = box
    return f"{cls} {(x0 + x1) / 128} {(y0 + y1) / 128} {(x1 - x0) / 64} {(y1 - y0) / 64} 0"


@pytest.fixture
def calibration_setup(tmp_path):
    """Two members (one 2 px off) and 9 frames: A is a person in every frame, B in the even ones,
    C is never there. Frames 2, 5, 8 are held out."""
    models = tmp_path / "models"
    models.mkdir()
    for t, shift in enumerate((0, 2)):
        constant_head_model(models / f"m{t}.onnx", head(shift), metadata={"names": "{0: 'car', 1: 'person'}"})
    manifest = EnsembleManifest(classes=["car", "person"], members=[MemberEntry("m0.onnx"), MemberEntry("m1.onnx")],
                                postprocess={"thresholds": (0.9, 1.4)}).save(models / "ensemble.json")
    data = tmp_path / "data"
    data.mkdir()
    (data / "classes.txt").write_text("car\nperson\n")
    for k in range(FRAMES):
        write_yolo_frame(data, f"f{k}", [label_line(1, A)] + ([label_line(1, B)] if k % 2 == 0 else []), 64, 64)
    return manifest, data


def test_calibrate_writes_a_manifest_that_detect_runs(calibration_setup, tmp_path, capsys):
    manifest, data = calibration_setup
    out = tmp_path / "calibrated" / "ensemble.json"
    out.parent.mkdir()
    assert main(["ensemble", "calibrate", "--ensemble", str(manifest), "--dataset", str(data), "--out", str(out),
                 "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == {"fit": 6, "held_out": 3} and report["backup"] is None
    # Per member and frame: A correct, B correct in 3 of the 6 fit frames, C never; 6 of each.
    for member in report["members"]:
        assert member["detections"] == 27 and member["correct"] == 9 + 5 and member["classes_with_own_map"] == []
        assert member["ece"]["after"] < member["ece"]["before"]
    written = load_manifest(out, allow_outside_paths=True)   # saved elsewhere: its members lie in ../
    for entry in written.members:
        pooled = entry.calibration["pooled"]
        assert pooled["score"] == [0.0, 0.3, 0.5, 0.9, 1.0]
        assert pooled["probability"] == pytest.approx([0.0, 0.0, 0.5, 7 / 8, 7 / 8])   # (6 + 1) / (6 + 2)
        assert entry.calibration["ece"]["held_out_frames"] == 3 and entry.calibration["fit"]["frames"] == 6
    # A and B: 14 pairs of IoU 14/18, both kept once calibrated (7/8 and 1/2 >= 0.25).
    assert report["affinity"]["pairs"] == 14 and report["affinity"]["affinity_threshold"] == 0.77
    assert written.postprocess == {"thresholds": (0.9, 1.4), "affinity_threshold": 0.77}
    assert written.member_paths() == load_manifest(manifest).member_paths()

    detected = tmp_path / "det"
    assert main(["detect", "--ensemble", str(out), "--allow-outside-paths", "--source", str(data / "images"),
                 "--out", str(detected), "--quiet", "--no-render"]) == 0
    frame = json.loads((detected / "detections.jsonl").read_text().splitlines()[0])
    by_confidence = sorted(frame["objects"], key=lambda o: -o["confidence"])
    # C (raw 0.3) maps to 0 and is gone; A and B merge at θ_aff 0.77 with their calibrated scores.
    assert [o["confidence"] for o in by_confidence] == pytest.approx([7 / 8, 0.5])
    assert [o["detected"] for o in by_confidence] == [2, 2]
    assert by_confidence[0]["probs"] == pytest.approx([0.0, 7 / 8])   # car 0.01 → 0: no lift of a loser


def test_calibrate_in_place_keeps_the_original_as_a_backup(calibration_setup, capsys):
    manifest, data = calibration_setup
    original = manifest.read_text()
    assert main(["ensemble", "calibrate", "--ensemble", str(manifest), "--dataset", str(data), "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["backup"] == str(manifest) + ".bak"
    assert (manifest.parent / "ensemble.json.bak").read_text() == original
    assert all(entry.calibration for entry in load_manifest(manifest).members)


def test_calibration_data_that_never_matches_is_bad_input(calibration_setup, tmp_path, capsys):
    manifest, data = calibration_setup
    for label in (data / "labels").iterdir():
        label.write_text("0 0.9 0.9 0.1 0.1 0\n")                # a car where no member looks
    assert main(["ensemble", "calibrate", "--ensemble", str(manifest), "--dataset", str(data), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(manifest) in err and "members[0] (m0.onnx)" in err
    assert not (manifest.parent / "ensemble.json.bak").exists()


def test_the_recommended_postprocess_of_an_uncalibrated_ensemble(calibration_setup):
    from sotif.evaluation.member_calibration import recommend_postprocess
    from sotif.evaluation.members import load_ground_truth

    manifest, data = calibration_setup
    settings, affinity = recommend_postprocess(load_manifest(manifest), load_ground_truth(data))
    # Raw scores: A (0.9) and B (0.5) pass 0.25 uncalibrated too; C is never right.
    assert settings == {"conf_threshold": 0.25, "iou_threshold": 0.45, "affinity_threshold": 0.77}
    assert affinity["pairs"] == 14


@pytest.mark.slow
def test_the_shipped_calibration_is_what_coco128_gives(shared_dir, tmp_path):
    """`sotif ensemble calibrate --ensemble coco-mixed --dataset examples/coco128.yaml` reproduces
    the committed manifest's maps, ECE and θ_aff."""
    from pathlib import Path

    from sotif.evaluation.member_calibration import calibrate_manifest
    from sotif.evaluation.members import load_ground_truth
    from sotif.perception.ensemble import shipped_manifest_path

    shipped = load_manifest(shipped_manifest_path("coco-mixed"))
    copy = tmp_path / "ensemble.json"
    copy.write_text(shipped.path.read_text(encoding="utf-8"))
    for entry in shipped.members:   # the copy's members are the shipped files, by link
        (tmp_path / entry.onnx).symlink_to(shipped.path.parent / entry.onnx)
    yaml = Path(__file__).resolve().parents[2] / "examples" / "coco128.yaml"
    calibrate_manifest(copy, load_ground_truth(yaml), out=copy, dataset_label="examples/coco128.yaml")
    again = load_manifest(copy)
    for rebuilt, committed in zip(again.members, shipped.members, strict=True):
        _assert_same_maps(rebuilt.calibration, committed.calibration, rebuilt.onnx)
    assert again.postprocess == shipped.postprocess


def _assert_same_maps(rebuilt, committed, where: str) -> None:
    """The maps are stored rounded to 6 decimals; another ONNX Runtime or OpenCV build moves a
    member's scores in the last float bits, which can flip that rounding by one unit (1e-6), so
    numbers compare within 1e-5 and everything else exactly."""
    if isinstance(committed, dict):
        assert isinstance(rebuilt, dict) and set(rebuilt) == set(committed), where
        for key in committed:
            _assert_same_maps(rebuilt[key], committed[key], f"{where}/{key}")
    elif isinstance(committed, list):
        assert isinstance(rebuilt, list) and len(rebuilt) == len(committed), where
        for i, (r, c) in enumerate(zip(rebuilt, committed)):
            _assert_same_maps(r, c, f"{where}[{i}]")
    elif isinstance(committed, float) and not isinstance(committed, bool):
        assert rebuilt == pytest.approx(committed, abs=1e-5), where
    else:
        assert rebuilt == committed, where

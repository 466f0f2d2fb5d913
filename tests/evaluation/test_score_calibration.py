"""Calibration checked on held-out frames, its warnings, the learned score's fit and the thresholds
file that carries it."""

import json
from pathlib import Path

import numpy as np
import pytest

from sotif.data.datasets import GroundTruth, GroundTruthFrame
from sotif.errors import InputError
from sotif.evaluation.calibration import (
    calibrate,
    calibrate_evaluation,
    fit_score,
    frame_folds,
    read_thresholds,
    threshold_grid,
)
from sotif.evaluation.pesotif import evaluate, score_dataset
from sotif.evaluation.protocol import CORRECT, GHOST, Results
from sotif.evaluation.risk import compare_scores
from sotif.quantify.merge import merge_members
from sotif.quantify.types import MemberDetections


def _results(accurate_scores, inaccurate_scores) -> Results:
    """Frame k holds one accurate-easy result scored ``accurate_scores[k]`` and one inaccurate
    (ghost) scored ``inaccurate_scores[k]``."""
    n = len(accurate_scores)
    frame = np.repeat(np.arange(n), 2)
    outcome = np.tile([CORRECT, GHOST], n)
    score = np.column_stack([accurate_scores, inaccurate_scores]).reshape(-1).astype(float)
    zeros = np.zeros(2 * n, dtype=np.int64)
    return Results(frame, np.tile([0, 1], n), np.where(outcome == CORRECT, 0, -1), outcome, np.zeros(2 * n, bool),
                   score, zeros, zeros, np.ones(2 * n))


# Ten frames: accurate-easy scores 0.0 .. 0.9, inaccurate 0.95 .. 1.04. On all frames the best rule
# warns from midway between 0.9 and 0.95: every inaccurate result, no false alert.
SEPARABLE = _results(np.arange(10) / 10, 0.95 + np.arange(10) / 100)


def test_folds_hold_each_frame_out_once_deterministically():
    frame = np.repeat(np.arange(12), 3)
    fold = frame_folds(frame, 5, seed=3)
    assert (fold == frame_folds(frame, 5, seed=3)).all() and not (fold == frame_folds(frame, 5, seed=4)).all()
    for k in range(12):  # every result of a frame in the same fold
        assert np.unique(fold[frame == k]).size == 1
    assert sorted(np.bincount(fold[::3]).tolist()) == [2, 2, 2, 3, 3]


def test_held_out_operating_point_and_a_ceiling_it_cannot_meet():
    result = calibrate(SEPARABLE, 0.1, folds=5, seed=0)
    assert result["thresholds"][1] == pytest.approx(0.925) and result["at_theta_mh"]["FAR"] == 0.0
    held = result["held_out"]
    # The fold holding frame 9 (accurate 0.9) was calibrated on frames whose highest accurate score
    # is lower, so its threshold warns that accurate result: 1 false alert among 11 warnings.
    assert held["frames"] == 10 and held["at_theta_mh"]["FAR"] == pytest.approx(1 / 11, abs=1e-6)
    assert sum(held["at_theta_mh"]["cells"].values()) == len(SEPARABLE)  # every result held out once
    assert result["warnings"] == []
    with pytest.raises(InputError, match="FAR ceiling 0 is not met on held-out frames.*FAR 0.09091"):
        calibrate(SEPARABLE, 0.0, folds=5, seed=0)


def test_warnings_for_warn_all_and_warn_none(hand_dataset):
    hand = score_dataset(hand_dataset[0], detections=hand_dataset[1], thresholds=(1.2, 1.6)).results
    result = calibrate(hand, 0.25)  # the [0, 0] of test_calibration.py: caution and warning on everything
    assert result["thresholds"] == [0.0, 0.0]
    assert any(w.startswith("theta_lm = 0 warns every object") and "'warn all'" in w for w in result["warnings"])
    assert any(w.startswith("theta_mh = 0 warns every object") for w in result["warnings"])
    assert any("2 frames are too few for a held-out check" in w for w in result["warnings"])
    # Accurate results score higher than inaccurate ones: only warning nothing keeps FAR at 0.
    backwards = calibrate(_results(np.full(10, 0.9), np.full(10, 0.1)), 0.0)
    assert backwards["thresholds"][1] > 0.9 and backwards["held_out"]["at_theta_mh"]["FAR"] is None
    assert any(w.startswith("theta_mh") and "warns no object" in w and "no threshold that warns meets" in w
               for w in backwards["warnings"])
    # The best rule warns all but 3 accurate results (97 of 100 objects): close to warn-all, and said so.
    nearly = calibrate(_results(np.r_[np.zeros(3), np.full(47, 2.0)], np.ones(50)), 1.0, folds=2)
    assert nearly["thresholds"] == [0.5, 0.5]
    assert any("warns 97.0 % of the objects" in w for w in nearly["warnings"])


def test_bounded_scores_keep_their_thresholds_in_range():
    grid = threshold_grid(np.array([0.2, 0.6, 0.9]), upper=1.0)
    np.testing.assert_allclose(grid, [0.0, 0.4, 0.75, 0.95])
    assert threshold_grid(np.array([0.2, 1.0]), upper=1.0)[-1] == 1.0
    backwards = calibrate(_results(np.full(10, 0.9), np.full(10, 0.1)), 0.0, score="confidence")
    assert backwards["score"] == "confidence" and backwards["thresholds"][1] == pytest.approx(0.95)


def _learnable_evaluation(frames: int = 12) -> tuple:
    """Per frame one labelled car, found by both members with p 0.9, and a ghost only one member
    sees with p 0.4: the learned score can tell them apart."""
    rng = np.random.default_rng(0)
    gt_frames, predictions = [], []
    for k in range(frames):
        x = float(rng.uniform(0, 50))
        car, ghost = [x, 10.0, x + 30.0, 40.0], [x + 100.0, 50.0, x + 120.0, 70.0]
        gt_frames.append(GroundTruthFrame(f"{k}.jpg", 200, 100, [car], [0], [False], f"{k}.jpg"))
        sure = MemberDetections(np.array([car]), np.array([[0.9 - 0.01 * (k % 3), 0.05]]), 0)
        both = MemberDetections(np.array([car, ghost]), np.array([[0.88, 0.05], [0.4, 0.1]]), 1)
        predictions.append(merge_members([sure, both], class_names=("car", "person")))
    gt = GroundTruth(gt_frames, ("car", "person"), Path("learnable"))
    return gt, predictions


def test_fit_score_cross_fits_and_is_deterministic():
    ev = evaluate(*_learnable_evaluation(), thresholds=(1.2, 1.6))
    fitted = fit_score(ev, folds=4, seed=1)
    again = fit_score(ev, folds=4, seed=1)
    assert fitted.model == again.model and np.array_equal(fitted.out_of_fold, again.out_of_fold)
    ghosts = ev.all_results.outcome == GHOST
    assert ghosts.sum() == 12 and (fitted.out_of_fold[ghosts] > 0.5).all()
    assert (fitted.out_of_fold[~ghosts] < 0.5).all()
    assert fitted.model.fitted_on["objects"] == 24 and fitted.model.fitted_on["cross_fitted"] == {"folds": 4,
                                                                                                    "seed": 1}
    report = compare_scores(ev, folds=4, seed=1)
    assert report["misses_ignored"]["learned"]["AUROC"] == 1.0
    assert report["values_from"]["learned"].startswith("cross-fitted on this data (4 folds")


def test_fit_score_refuses_what_it_cannot_fit(hand_dataset):
    hand = score_dataset(hand_dataset[0], detections=hand_dataset[1], thresholds=(1.2, 1.6))
    with pytest.raises(InputError, match="needs every object's member entropies"):
        fit_score(hand)
    gt, predictions = _learnable_evaluation(3)
    with pytest.raises(InputError, match="over 5 folds needs at least 5 frames"):
        fit_score(evaluate(gt, predictions, thresholds=(1.2, 1.6)))
    assert "cannot be fitted" in compare_scores(hand)["misses_counted"]["learned"]["null_reasons"]["score"]


def test_calibrate_with_fit_writes_a_thresholds_file_the_ensemble_uses(tmp_path):
    gt, predictions = _learnable_evaluation()
    ev = evaluate(gt, predictions, thresholds=(1.2, 1.6))
    result = calibrate_evaluation(ev, 0.108, fit=True, folds=4, seed=1)
    assert result["score"] == "learned" and result["model"]["kind"] == "logistic"
    assert 0.0 <= result["thresholds"][0] <= result["thresholds"][1] <= 1.0
    path = tmp_path / "thresholds.json"
    path.write_text(json.dumps(result))
    loaded = read_thresholds(path)
    assert loaded.score == "learned" and loaded.thresholds == tuple(result["thresholds"])
    assert loaded.model.to_json() == result["model"]
    levels = [merge_members([MemberDetections(p.boxes, p.probs, 0)], score="learned", thresholds=loaded.thresholds,
                            learned=loaded.model).level for p in predictions[:1]]
    assert levels[0].shape == (2,)
    # Without fitting, the evaluation's own score is calibrated.
    assert calibrate_evaluation(ev, 0.108, folds=4)["score"] == "sotif"


def test_read_thresholds_checks_the_file(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"thresholds": [1.2, 1.6]}))  # written before scores were selectable
    assert read_thresholds(path).score == "sotif" and read_thresholds(path).model is None
    path.write_text(json.dumps({"score": "confidence", "thresholds": [1.2, 1.6]}))
    with pytest.raises(InputError, match="t.json: thresholds 1.2, 1.6 lie outside the confidence score's range"):
        read_thresholds(path)
    path.write_text(json.dumps({"score": "learned", "thresholds": [0.5, 0.7]}))
    with pytest.raises(InputError, match="learned score without its model"):
        read_thresholds(path)
    path.write_text("{")
    with pytest.raises(InputError, match='expected {"thresholds"'):
        read_thresholds(path)
    with pytest.raises(InputError, match="thresholds file not found"):
        read_thresholds(tmp_path / "missing.json")

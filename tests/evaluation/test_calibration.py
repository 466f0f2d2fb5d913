"""Calibration on the hand-built dataset (test_pesotif.py), every candidate worked out by hand.

Scores: accurate 0.5 (E), 2.0 (H), 1.4 (E), 1.5 (H); inaccurate 1.3, 0.1, 1.7, 0.3 (all E) plus
two misses. Candidate thresholds: 0 (warn all), the midpoints 0.2 0.4 0.9 1.35 1.45 1.6 1.85, and
3.0 (warn none). CQS / FAR at each:
    0: .6/.25   0.2: .5/.286   0.4: .4/.333   0.9: .5/.2   1.35: .4/.25   1.45: .5/0   1.6: .5/0
    1.85: .4/0   3.0: .4/undefined
"""

import json

import numpy as np
import pytest

from sotif.cli import main
from sotif.errors import InputError
from sotif.evaluation.calibration import calibrate, sweep, threshold_grid
from sotif.evaluation.pesotif import score_dataset
from sotif.evaluation.protocol import Results


@pytest.fixture
def hand_results(hand_dataset):
    return score_dataset(hand_dataset[0], detections=hand_dataset[1], thresholds=(1.2, 1.6)).results


def test_grid_and_sweep(hand_results):
    grid = threshold_grid(hand_results.score[hand_results.scored])
    np.testing.assert_allclose(grid, [0, 0.2, 0.4, 0.9, 1.35, 1.45, 1.6, 1.85, 3.0])
    curve = sweep(hand_results, grid)
    np.testing.assert_allclose(curve["CQS"], [.6, .5, .4, .5, .4, .5, .5, .4, .4])
    np.testing.assert_allclose(curve["FAR"][:-1], [.25, 2 / 7, 1 / 3, .2, .25, 0, 0, 0])
    assert np.isnan(curve["FAR"][-1]) and curve["ACR"][-1] == 0.0


@pytest.mark.parametrize("ceiling, expected", [
    (0.2, [0.0, 1.6]),   # θ_mh: CQS .5 at 0.9/1.45/1.6 -> FAR 0 -> higher; θ_lm: CQS .6 at 0
    (0.0, [0.0, 1.6]),
    (0.25, [0.0, 0.0]),  # the best CQS overall already meets the ceiling
])
def test_calibrate(hand_results, ceiling, expected):
    result = calibrate(hand_results, ceiling)
    assert result["thresholds"] == pytest.approx(expected)
    assert result["at_theta_mh"]["FAR"] is None or result["at_theta_mh"]["FAR"] <= ceiling
    assert result["at_theta_lm"]["CQS"] == pytest.approx(0.6)


def test_calibrate_bad_input():
    with pytest.raises(InputError, match="FAR ceiling"):
        calibrate(Results.concatenate([]), 1.5)
    with pytest.raises(InputError, match="no results"):
        calibrate(Results.concatenate([]), 0.1)


def test_thin_grid_on_many_scores():
    grid = threshold_grid(np.linspace(0, 5, 10_000), max_points=64)
    assert grid.size <= 66 and grid[0] == 0.0 and grid[-1] > 5.0


def test_cli_calibrate_writes_thresholds_detect_accepts(hand_dataset, tmp_path, capsys):
    dataset, detections = hand_dataset
    out = tmp_path / "cal"
    assert main(["evaluate", "calibrate", "--dataset", str(dataset), "--detections", str(detections),
                 "--out", str(out), "--far-ceiling", "0.2", "--quiet"]) == 0
    data = json.loads((out / "thresholds.json").read_text())
    assert data["thresholds"] == pytest.approx([0.0, 1.6])
    assert (out / "acr_far_curve.png").stat().st_size > 0
    # The same file drives the evaluation (and `sotif detect --thresholds-file`).
    assert main(["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections),
                 "--out", str(tmp_path / "ev"), "--thresholds-file", str(out / "thresholds.json"),
                 "--quiet"]) == 0
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["thresholds"]["theta_mh"] == pytest.approx(1.6)
    assert metrics["thresholds"]["source"] == str(out / "thresholds.json")

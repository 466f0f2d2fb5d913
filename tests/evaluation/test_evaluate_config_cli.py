"""`sotif evaluate --config`: the file's match rule and thresholds score, config.json reproduces."""

import json

import pytest

from sotif.cli import main


def test_evaluate_from_a_config_file_and_again_from_its_config_json(hand_dataset, tmp_path, capsys):
    dataset, detections = hand_dataset
    path = tmp_path / "eval.toml"
    path.write_text("[postprocess]\nthresholds = [0.4, 1.45]\n[evaluation]\nwarn = \"high\"\n")
    first, second = tmp_path / "first", tmp_path / "second"
    common = ["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections), "--quiet"]
    assert main(common + ["--config", str(path), "--out", str(first)]) == 0
    metrics = json.loads((first / "metrics.json").read_text())
    # As test_pesotif's --warn high --thresholds 0.4 1.45, with the file as the source.
    assert metrics["counts"]["U"] == 3 and metrics["FAR"] == 0.0
    assert metrics["thresholds"] == {"theta_lm": 0.4, "theta_mh": 1.45, "warn_threshold": 1.45, "source": str(path)}
    written = json.loads((first / "config.json").read_text())
    assert written["evaluation"]["warn"] == "high" and written["postprocess"]["thresholds"] == [0.4, 1.45]

    assert main(common + ["--config", str(first / "config.json"), "--out", str(second)]) == 0
    again = json.loads((second / "metrics.json").read_text())
    assert json.loads((second / "config.json").read_text()) == written
    for key in ("ACR", "FAR", "CQS", "UQS", "mAP50", "AUROC", "counts", "per_category"):
        assert again[key] == metrics[key], key
    capsys.readouterr()


def test_calibrate_takes_its_far_ceiling_from_the_file(hand_dataset, tmp_path, capsys):
    dataset, detections = hand_dataset
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({"calibration": {"far_ceiling": 0.15}}))
    out = tmp_path / "cal"
    assert main(["evaluate", "calibrate", "--dataset", str(dataset), "--detections", str(detections),
                 "--config", str(path), "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "thresholds.json").read_text())["thresholds"] == pytest.approx([0.0, 1.6])
    assert json.loads((out / "config.json").read_text())["calibration"] == {"far_ceiling": 0.15}
    path.write_text(json.dumps({"calibration": {"far_ceiling": 1.5}}))
    assert main(["evaluate", "calibrate", "--dataset", str(dataset), "--detections", str(detections),
                 "--config", str(path), "--out", str(out), "--quiet"]) == 2
    assert f"{path}: calibration: far_ceiling must lie in [0, 1]" in capsys.readouterr().err


@pytest.mark.parametrize("option,message", [
    (["--match-iou", "0"], "--match-iou: evaluation: IoU threshold must lie in (0, 1]"),
    (["--thresholds", "1.6", "1.2"], "--thresholds: postprocess: thresholds need θ_lm ≤ θ_mh"),
    (["--thresholds", "-1", "1.2"], "--thresholds: postprocess.thresholds: θ_lm and θ_mh must lie in [0,"),
])
def test_bad_evaluation_values_name_the_option_and_key(hand_dataset, tmp_path, capsys, option, message):
    dataset, detections = hand_dataset
    assert main(["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections),
                 "--out", str(tmp_path / "o"), "--quiet", *option]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err

"""Which ensemble a command runs when none is named, and the risk score the levels follow."""

import json

import cv2
import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.cli import main
from sotif.quantify.entropy import uncertainty_level
from sotif.quantify.types import PESOTIF_CLASSES

NAMES = "{" + ", ".join(f"{i}: '{n}'" for i, n in enumerate(PESOTIF_CLASSES)) + "}"


@pytest.fixture(scope="module")
def person_model(tmp_path_factory):
    probs = np.full((1, 11), 0.02)
    probs[0, 6], probs[0, 10] = 0.85, 0.3
    head = ultralytics_head(np.array([[168.0, 90.5, 6.0, 13.0]]), probs)
    return str(constant_head_model(tmp_path_factory.mktemp("models") / "person.onnx", head, imgsz=(192, 320),
                                   metadata={"names": NAMES, "preprocess": "resize"}))


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    path = tmp_path_factory.mktemp("frames") / "frame.jpg"
    cv2.imwrite(str(path), np.full((192, 320, 3), 90, np.uint8))
    return str(path)


def detect(out, *args):
    assert main(["detect", "--out", str(out), "--quiet", "--no-render", *args]) == 0
    line = json.loads((out / "detections.jsonl").read_text().splitlines()[0])
    return line, json.loads((out / "config.json").read_text())


def test_real_images_get_the_coco_detectors_in_pesotifs_taxonomy(image, tmp_path):
    line, config = detect(tmp_path / "default", "--source", image)
    assert config["ensemble"]["manifest"] == "coco-mixed" and line["members"] == 4
    assert tuple(line["class_names"]) == PESOTIF_CLASSES
    line, config = detect(tmp_path / "builtin", "--source", image, "--ensemble", "builtin")
    assert config["ensemble"]["manifest"] == "builtin" and line["members"] == 5


def test_models_named_by_the_user_keep_their_own_taxonomy(person_model, image, tmp_path):
    line, config = detect(tmp_path / "models", "--source", image, "--models", person_model)
    assert config["ensemble"]["manifest"] is None and config["ensemble"]["classes"] is None
    assert line["members"] == 1


def test_the_synthetic_world_gets_the_built_in_ensemble(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--out", str(out), "--quiet", "--duration", "0.2"]) == 0
    assert json.loads((out / "config.json").read_text())["ensemble"]["manifest"] == "builtin"


@pytest.mark.parametrize("score,thresholds", [("sotif", [1.2, 1.6]), ("confidence", [0.5, 0.7]),
                                              ("epistemic", [0.2, 0.4])])
def test_levels_follow_the_selected_score_on_its_own_scale(person_model, image, tmp_path, score, thresholds):
    line, config = detect(tmp_path / score, "--source", image, "--models", person_model, person_model,
                          "--score", score)
    assert config["postprocess"]["score"] == score and config["postprocess"]["thresholds"] == thresholds
    assert line["score"] == score and line["objects"]
    for obj in line["objects"]:
        assert set(obj["scores"]) >= {"sotif", "confidence", "epistemic"}
        assert obj["level"] == uncertainty_level(obj["scores"][score], tuple(thresholds))


def test_a_thresholds_file_brings_its_score_and_refuses_another(person_model, image, tmp_path, capsys):
    calibrated = tmp_path / "thresholds.json"
    calibrated.write_text(json.dumps({"thresholds": [0.1, 0.9], "score": "confidence"}))
    _, config = detect(tmp_path / "adopted", "--source", image, "--models", person_model,
                       "--thresholds-file", str(calibrated))
    assert config["postprocess"]["score"] == "confidence" and config["postprocess"]["thresholds"] == [0.1, 0.9]
    previous = tmp_path / "adopted" / "detections.jsonl"
    before = previous.read_bytes()
    capsys.readouterr()
    assert main(["detect", "--out", str(tmp_path / "adopted"), "--source", image, "--models", person_model,
                 "--score", "sotif", "--thresholds-file", str(calibrated)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(calibrated) in err[0] and "'confidence' score" in err[0]
    assert previous.read_bytes() == before


def test_an_unknown_ensemble_name_is_a_missing_manifest(image, tmp_path, capsys):
    assert main(["detect", "--out", str(tmp_path / "x"), "--source", image, "--ensemble", "coco-mixd"]) == 2
    assert "coco-mixd" in capsys.readouterr().err


def test_the_learned_score_is_fitted_by_calibrate_and_drives_detect(person_model, image, tmp_path, capsys):
    """`evaluate calibrate --fit-score` stores the model beside its thresholds; `detect` with that
    file selects the learned score and its levels follow it."""
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent / "evaluation"))
    from eval_builders import write_detections, write_yolo_frame

    from sotif.quantify.merge import merge_members
    from sotif.quantify.types import MemberDetections

    dataset, frames = tmp_path / "data", []
    rng = np.random.default_rng(0)
    for k in range(24):
        x = float(rng.uniform(0, 50))
        car, ghost = [x, 10.0, x + 30.0, 40.0], [x + 100.0, 50.0, x + 120.0, 70.0]
        write_yolo_frame(dataset, f"{k:02d}", [f"0 {(x + 15) / 200:.6f} 0.25 0.15 0.3 0"], width=200, height=100)
        sure = MemberDetections(np.array([car]), np.array([[0.9 - 0.01 * (k % 3), 0.05]]), 0)
        both = MemberDetections(np.array([car, ghost]), np.array([[0.88, 0.05], [0.4, 0.1]]), 1)
        objects = merge_members([sure, both], class_names=("car", "person"))
        frames.append((str(dataset / "images" / f"{k:02d}.png"), 200, 100, objects))
    (dataset / "classes.txt").write_text("car\nperson\n")
    saved = write_detections(tmp_path / "detections.jsonl", frames)
    assert main(["evaluate", "calibrate", "--dataset", str(dataset), "--detections", str(saved),
                 "--out", str(tmp_path / "cal"), "--fit-score", "--quiet"]) == 0
    calibrated = json.loads((tmp_path / "cal" / "thresholds.json").read_text())
    assert calibrated["score"] == "learned" and calibrated["model"]
    line, config = detect(tmp_path / "learned", "--source", image, "--models", person_model,
                          "--thresholds-file", str(tmp_path / "cal" / "thresholds.json"))
    assert config["postprocess"]["score"] == "learned" and config["postprocess"]["learned"]
    for obj in line["objects"]:
        assert 0.0 <= obj["scores"]["learned"] <= 1.0
        assert obj["level"] == uncertainty_level(obj["scores"]["learned"], tuple(calibrated["thresholds"]))

"""The CI path: a tiny ultralytics model from .yaml, trained, exported, run through `sotif detect`."""

from __future__ import annotations

import ast
import json
import shutil

import numpy as np
from yolo_builders import NAMES, requires_ultralytics

from sotif.cli import main
from sotif.data.manifest import load_manifest
from sotif.data.sources import read_image
from sotif.perception.backends.onnx import OnnxDetector, preprocess

pytestmark = requires_ultralytics


def test_manifest_lists_members_seeds_recipe_and_metrics(tiny_ensemble, tiny_data):
    m = load_manifest(tiny_ensemble / "ensemble.json")
    assert [e.seed for e in m.members] == [7, 8]
    assert m.classes == list(NAMES) and m.layout == "ultralytics" and m.image_size == [64, 64]
    assert m.recipe["epochs"] == 1 and m.recipe["framework"] == "ultralytics"
    assert m.recipe["data"] == str(tiny_data.resolve())
    for entry in m.members:
        assert (tiny_ensemble / entry.weights).is_file() and (tiny_ensemble / entry.onnx).is_file()
        assert 0.0 <= entry.metrics["val_mAP50"] <= 1.0
        assert max(entry.metrics["export_parity"]["probabilities"], entry.metrics["export_parity"]["boxes"]) <= 1e-4
    # Round trip: what is saved reads back as the same manifest.
    again = load_manifest(m.save(tiny_ensemble / "copy.json"))
    assert again.to_json() == m.to_json()
    assert again.member_paths() == m.member_paths()


def test_seeds_give_different_members(tiny_ensemble, tiny_data):
    image = read_image(next((tiny_data.parent / "images" / "val").iterdir()))
    outputs = []
    for onnx in sorted(tiny_ensemble.glob("member*.onnx")):
        det = OnnxDetector(onnx)
        tensor, _ = preprocess(image, det.spec)
        outputs.append(det.session.run(None, {det.input_name: tensor})[0])
    assert outputs[0].shape == outputs[1].shape == (1, 4 + len(NAMES), 64 // 4 * 64 // 4 + 64 // 8 * 64 // 8)
    assert np.abs(outputs[0] - outputs[1]).max() > 1e-3


def test_detect_runs_the_trained_ensemble(tiny_ensemble, tiny_data, tmp_path):
    # One epoch leaves every probability far below the usual thresholds: keep all candidates.
    out = tmp_path / "det"
    rc = main(["detect", "--ensemble", str(tiny_ensemble / "ensemble.json"), "--source",
               str(tiny_data.parent / "images" / "val"), "--out", str(out), "--conf", "0", "--quiet",
               "--no-render"])
    assert rc == 0
    frames = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    assert len(frames) == 2 and all("error" not in f for f in frames)
    assert all(f["members"] == 2 and f["class_names"] == list(NAMES) for f in frames)
    objects = [o for f in frames for o in f["objects"]]
    assert objects and all(1 <= o["detected"] <= 2 and len(o["probs"]) == 2 for o in objects)


def test_export_matches_the_framework_and_carries_metadata(tiny_ensemble, tiny_data, tmp_path, capsys):
    import torch
    from ultralytics import YOLO

    weights = tiny_ensemble / "member0.pt"
    onnx = tmp_path / "m.onnx"
    assert main(["ensemble", "export", str(weights), "-o", str(onnx), "--imgsz", "64"]) == 2
    assert "--trust-checkpoint" in capsys.readouterr().err and not onnx.exists()
    assert main(["ensemble", "export", str(weights), "-o", str(onnx), "--imgsz", "64", "--trust-checkpoint"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["layout"] == "ultralytics" and report["classes"] == 2

    det = OnnxDetector(onnx)
    meta = det.session.get_modelmeta().custom_metadata_map
    assert ast.literal_eval(meta["names"]) == dict(enumerate(NAMES))
    assert (meta["layout"], meta["imgsz"], meta["stride"]) == ("ultralytics", "[64, 64]", "8")
    assert det.layout == "ultralytics" and det.class_names == NAMES

    # The reference is ultralytics' own loader and eval-mode forward, on a real letterboxed image.
    tensor, _ = preprocess(read_image(next((tiny_data.parent / "images" / "val").iterdir())), det.spec)
    model = YOLO(str(weights)).model.float().eval()
    with torch.no_grad():
        expected = model(torch.from_numpy(tensor))[0].numpy()
    got = det.session.run(None, {det.input_name: tensor})[0]
    assert np.abs(got[:, 4:] - expected[:, 4:]).max() <= 1e-4
    assert np.abs(got[:, :4] - expected[:, :4]).max() / 64 <= 1e-4


def test_resume_trains_only_missing_members(tiny_ensemble, tiny_data, tiny_model, tmp_path, capsys):
    folder = tmp_path / "ens"
    shutil.copytree(tiny_ensemble, folder)
    before = {p.name: p.stat().st_mtime_ns for p in folder.glob("member*.onnx")}
    rc = main(["ensemble", "train", "--model", str(tiny_model), "--data", str(tiny_data), "--out", str(folder),
               "--members", "3", "--seed", "7", "--epochs", "1", "--imgsz", "64", "--batch", "4"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "member 1/3 (seed 7): already trained, kept" in err and "member 2/3 (seed 8): already trained" in err
    assert "member 3/3 (seed 9): training" in err
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("member[01].onnx")} == before
    assert [m.seed for m in load_manifest(folder / "ensemble.json").members] == [7, 8, 9]


def test_resume_refuses_a_changed_recipe(tiny_ensemble, tiny_data, tiny_model, capsys):
    rc = main(["ensemble", "train", "--model", str(tiny_model), "--data", str(tiny_data), "--out",
               str(tiny_ensemble), "--members", "2", "--seed", "7", "--epochs", "2", "--imgsz", "64", "--batch", "4"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "different recipe (epochs differ)" in err and "ensemble.json" in err


def test_evaluate_reports_members_and_disagreement(tiny_ensemble, tiny_data, capsys):
    rc = main(["ensemble", "evaluate", "--dataset", str(tiny_data), "--ensemble",
               str(tiny_ensemble / "ensemble.json"), "--conf", "0", "--quiet"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["members"]) == 2 and report["frames_scored"] == 2
    d = report["disagreement"]
    assert d["members"] == 2 and sum(d["d_histogram"].values()) == d["objects"]
    assert d["objects_d_below_T"] == d["d_histogram"]["1"]

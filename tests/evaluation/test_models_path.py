"""Scoring by running real models (FastestDet, a COCO detector) equals re-scoring what they saved."""

import json
import shutil

import pytest

from sotif.cli import main

FRAMES = ["Environment/Rain/Natural/6", "Environment/Snow/Handcraft/1", "Environment/Illumination/Natural/3"]


@pytest.fixture
def small_pesotif(shared_dir, tmp_path):
    src = shared_dir / "data" / "pesotif-samples"
    dst = tmp_path / "pesotif"
    for name in FRAMES:
        for sub, ext in (("images", ".jpg"), ("labels", ".txt")):
            target = dst / sub / f"{name}{ext}"
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src / sub / f"{name}{ext}", target)
    shutil.copy(src / "classes.txt", dst / "classes.txt")
    return dst


def test_models_then_saved_detections(shared_dir, small_pesotif, tmp_path, capsys):
    model = shared_dir / "models" / "fastestdet.onnx"
    names = shared_dir / "models" / "coco.names"
    run = tmp_path / "run"
    assert main(["evaluate", "pesotif", "--dataset", str(small_pesotif), "--models", str(model), str(model),
                 "--names", str(names), "--out", str(run), "--quiet"]) == 0
    ran = json.loads((run / "metrics.json").read_text())
    assert ran["counts"]["frames_scored"] == 3 and ran["counts"]["objects"] > 0
    assert ran["inputs"]["models"] == [str(model), str(model)]
    rescored = tmp_path / "rescored"
    assert main(["evaluate", "pesotif", "--dataset", str(small_pesotif), "--detections",
                 str(run / "detections.jsonl"), "--out", str(rescored), "--quiet"]) == 0
    again = json.loads((rescored / "metrics.json").read_text())
    for key in ("ACR", "FAR", "CQS", "UQS", "mAP50", "mAP50_95", "AUROC", "counts", "per_category"):
        assert again[key] == ran[key], key

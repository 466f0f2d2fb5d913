"""The official YOLOv5n checkpoint: export parity with YOLOv5's own loader, and accuracy on coco128."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from yolo_builders import requires_yolov5

from sotif.cli import main
from sotif.data.sources import read_image
from sotif.perception.backends.onnx import OnnxDetector, preprocess

pytestmark = requires_yolov5

# YOLOv5's own loading (attempt_load's steps, without its hub download), run apart so that the
# tree's top-level `models`/`utils` never enter this process.
REFERENCE = """
import sys, numpy as np, torch
import yolov5.models.yolo  # appends the tree's root to sys.path: the pickle's `models.*` then resolve
ckpt = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
model = (ckpt.get("ema") or ckpt["model"]).float().fuse().eval()
with torch.no_grad():
    np.save(sys.argv[3], model(torch.from_numpy(np.load(sys.argv[2])))[0].numpy())
"""


@pytest.fixture(scope="module")
def yolov5n(shared_dir):
    return shared_dir / "models" / "yolov5n.pt"


@pytest.fixture(scope="module")
def exported(yolov5n, tmp_path_factory):
    onnx = tmp_path_factory.mktemp("y5") / "yolov5n.onnx"
    assert main(["ensemble", "export", str(yolov5n), "-o", str(onnx), "--imgsz", "320", "--trust-checkpoint"]) == 0
    return onnx


def test_refuses_the_official_checkpoint_without_trust(yolov5n, tmp_path, capsys):
    out = tmp_path / "y.onnx"
    assert main(["ensemble", "export", str(yolov5n), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "refusing to load this yolov5 checkpoint" in err and "models.yolo.Model" in err
    assert not out.exists()


def test_export_matches_yolov5s_own_output(exported, yolov5n, shared_dir, tmp_path):
    det = OnnxDetector(exported)
    meta = det.session.get_modelmeta().custom_metadata_map
    names = ast.literal_eval(meta["names"])
    assert len(names) == 80 and names[0] == "person" and names[79] == "toothbrush"
    assert (meta["layout"], meta["imgsz"], meta["stride"]) == ("yolov5", "[320, 320]", "32")
    assert det.layout == "yolov5" and det.num_classes == 80

    images = sorted((shared_dir / "data" / "coco128" / "images" / "train").iterdir())[:2]
    tensor = np.concatenate([preprocess(read_image(p), det.spec)[0] for p in images])
    np.save(tmp_path / "x.npy", tensor)
    env = {**os.environ, "YOLO_OFFLINE": "1", "YOLO_CONFIG_DIR": os.environ["SOTIF_CACHE_DIR"]}
    subprocess.run([sys.executable, "-W", "ignore", "-c", REFERENCE, str(yolov5n), str(tmp_path / "x.npy"),
                    str(tmp_path / "y.npy")], check=True, env=env, capture_output=True, timeout=300)
    expected = np.load(tmp_path / "y.npy")
    got = det.session.run(None, {det.input_name: tensor})[0]
    assert got.shape == expected.shape == (2, 3 * (40 * 40 + 20 * 20 + 10 * 10), 85)
    assert np.abs(got[..., 4:] - expected[..., 4:]).max() <= 1e-4
    assert np.abs(got[..., :4] - expected[..., :4]).max() / 320 <= 1e-4
    assert expected[..., 4].max() > 0.5  # real objects in the images, not just background


def test_detect_on_coco128_agrees_with_the_labels(exported, shared_dir, tmp_path, capsys):
    data = tmp_path / "coco128.yaml"
    names = ast.literal_eval(OnnxDetector(exported).session.get_modelmeta().custom_metadata_map["names"])
    data.write_text(json.dumps({"path": str(shared_dir / "data" / "coco128"), "train": "images/train",
                                "names": names}))
    out = tmp_path / "det"
    assert main(["detect", "--models", str(exported), "--source", str(shared_dir / "data" / "coco128" / "images"),
                 "--out", str(out), "--conf", "0.001", "--iou", "0.6", "--no-render", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["ensemble", "evaluate", "--dataset", str(data), "--detections", str(out / "detections.jsonl")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames_scored"] == 128
    assert report["ensemble"]["mAP50"] >= 0.35

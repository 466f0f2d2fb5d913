"""The head-layout registry: the built-in layouts as registered units, and a layout that exists only
in this test (a made-up head) going through auto-detection, the ONNX backend and ``sotif detect``."""

import json

import cv2
import numpy as np
import pytest
from onnx_models import constant_head_model

from sotif import InputError
from sotif.cli import main
from sotif.perception.backends.onnx import OnnxDetector
from sotif.perception.detector import InputSpec
from sotif.perception.layouts import LAYOUTS, HeadLayout, layout_names, register_layout, resolve_layout


class ToyHead(HeadLayout):
    """One box per image: (B, 4+C), x0 y0 x1 y1 as fractions of the input, then C logits."""

    name = "toy"
    output = "(B, 4+C)"
    rank = 2
    resize = "resize"
    channels = "bgr"

    def num_classes(self, shape):
        return shape[1] - 4

    def rows(self, output):
        return output[None]

    def decode(self, output, spec):
        rows = self.rows(output)
        scale = np.array([spec.width, spec.height, spec.width, spec.height])
        return rows[:, :4] * scale, 1.0 / (1.0 + np.exp(-rows[:, 4:]))


TOY_OUTPUT = np.array([[0.25, 0.5, 0.75, 1.0, 2.0, -2.0]], np.float32)   # a person, a little car
SIGMOID_2 = 1.0 / (1.0 + np.exp(-2.0))


@pytest.fixture
def toy_layout():
    register_layout(ToyHead)
    yield LAYOUTS["toy"]
    del LAYOUTS["toy"]


@pytest.fixture
def toy_model(tmp_path):
    return constant_head_model(tmp_path / "toy.onnx", TOY_OUTPUT, metadata={"names": "{0: 'person', 1: 'car'}"})


@pytest.fixture
def wide_image(tmp_path):
    path = tmp_path / "img.png"
    cv2.imwrite(str(path), np.zeros((64, 128, 3), np.uint8))
    return path


def test_the_built_in_layouts_are_registered_in_order():
    assert layout_names()[:3] == ("ultralytics", "yolov5", "fastestdet")
    assert [(LAYOUTS[n].resize, LAYOUTS[n].channels) for n in layout_names()[:3]] == [
        ("letterbox", "rgb"), ("letterbox", "rgb"), ("resize", "bgr")]


def _rule_before_the_registry(shape, known):
    """The auto-detection the ONNX backend hard-coded before layouts were registered (the oracle)."""
    if len(shape) == 4 and shape[1] > 5:
        return "fastestdet"
    if len(shape) == 3:
        _, a, b = shape
        if known:
            if a == 4 + known:
                return "ultralytics"
            if b == 5 + known:
                return "yolov5"
        else:
            fits_ultralytics, fits_yolov5 = a >= 5, b >= 6
            if fits_ultralytics and (not fits_yolov5 or a < b):
                return "ultralytics"
            if fits_yolov5:
                return "yolov5"
    return None


def _resolved(shape, known):
    try:
        return resolve_layout(shape, None, known).name
    except InputError:
        return None


def test_auto_detection_is_the_rule_it_replaced():
    sizes = list(range(1, 16)) + [84, 85, 86, 8400, 25200]
    shapes = [(1, a, b) for a in sizes for b in sizes] + [(1, c, 22, 22) for c in range(1, 12)] + [(1, 85, 4, 4)]
    for known in (0, 1, 2, 3, 80):
        for shape in shapes + [(1, 7), (2, 2, 2, 2, 2)]:
            assert _resolved(shape, known) == _rule_before_the_registry(shape, known), (shape, known)


def test_stated_layouts_are_checked_against_the_registry_and_the_output_rank():
    assert resolve_layout((1, 9, 100), "yolov5", 0).name == "yolov5"
    with pytest.raises(InputError, match="unknown layout 'toy'; choose from ultralytics, yolov5, fastestdet"):
        resolve_layout((1, 6), "toy", 0)
    with pytest.raises(InputError, match="does not fit layout 'fastestdet'"):
        resolve_layout((1, 9, 100), "fastestdet", 0)
    with pytest.raises(InputError, match="leaves no class channels"):
        resolve_layout((1, 4, 100), "ultralytics", 0)


def test_a_layout_name_is_registered_once(toy_layout):
    with pytest.raises(ValueError, match="already registered"):
        register_layout(ToyHead)


def test_a_toy_layout_is_detected_from_its_output_shape(toy_layout, toy_model):
    assert "toy" in layout_names()
    det = OnnxDetector(toy_model)
    assert det.layout == "toy" and det.head is toy_layout and det.class_names == ("person", "car")
    assert det.spec == InputSpec(64, 64, "resize", "bgr")                 # the layout's own pre-processing
    cands = det(np.zeros((64, 128, 3), np.uint8))                          # 128 wide: x scaled by 2
    np.testing.assert_allclose(cands.boxes, [[32, 32, 96, 64]], atol=1e-5)
    np.testing.assert_allclose(cands.probs, [[SIGMOID_2, 1 - SIGMOID_2]], atol=1e-6)


def test_a_toy_layout_stated_in_the_model_metadata(toy_layout, tmp_path):
    path = constant_head_model(tmp_path / "meta.onnx", TOY_OUTPUT,
                               metadata={"layout": "toy", "preprocess": "letterbox"})
    det = OnnxDetector(path)
    assert det.layout == "toy" and det.spec == InputSpec(64, 64, "letterbox", "bgr")


def test_the_toy_shape_is_unknown_without_its_layout(toy_model):
    with pytest.raises(InputError, match="matches none of the known layouts"):
        OnnxDetector(toy_model)


def test_the_layout_option_offers_what_is_registered(toy_model, wide_image, tmp_path, capsys):
    args = ["detect", "--models", str(toy_model), "--layout", "toy", "--source", str(wide_image),
            "--out", str(tmp_path / "out"), "--quiet"]
    with pytest.raises(SystemExit) as refused:
        main(args)
    assert refused.value.code == 2 and "invalid choice: 'toy'" in capsys.readouterr().err


@pytest.mark.parametrize("stated", [True, False])
def test_sotif_detect_runs_a_toy_layout(toy_layout, toy_model, wide_image, tmp_path, stated):
    out = tmp_path / "out"
    layout = ["--layout", "toy"] if stated else []
    assert main(["detect", "--models", str(toy_model), str(toy_model), *layout, "--source", str(wide_image),
                 "--out", str(out), "--quiet"]) == 0
    [line] = [json.loads(text) for text in (out / "detections.jsonl").read_text().splitlines()]
    [obj] = line["objects"]
    assert obj["class"] == "person" and obj["detected"] == 2 and obj["members"] == 2
    np.testing.assert_allclose(obj["box"], [32, 32, 96, 64], atol=1e-3)
    np.testing.assert_allclose(obj["probs"], [SIGMOID_2, 1 - SIGMOID_2], atol=1e-4)

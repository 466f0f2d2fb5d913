"""The YOLOX, NanoDet and PP-PicoDet head layouts, decoded against values worked by hand on tiny
constant heads, and the pre-processing each layout, model and manifest entry asks for."""

import json

import numpy as np
import pytest
from onnx_models import constant_head_model, gfl_heads, one_hot_logits, ultralytics_head, yolox_head

from sotif import InputError
from sotif.perception.backends.onnx import OnnxDetector
from sotif.perception.detector import Detector, InputSpec, preprocess
from sotif.perception.ensemble import Ensemble
from sotif.perception.layouts import resolve_layout

NAMES = {"names": "{0: 'person', 1: 'car'}"}
CELLS_64 = (64, 16, 4)          # grids of strides 8, 16, 32 over a 64 px input
CELLS_64_PICODET = (64, 16, 4, 1)
WIDE = np.zeros((64, 128, 3), np.uint8)   # 128 wide, 64 high
SQUARE = np.zeros((64, 64, 3), np.uint8)


def test_yolox_decodes_raw_grid_rows_and_letterboxes_into_the_top_left(tmp_path):
    # Row 70 is stride 16 (after the 64 cells of stride 8), row 1, column 2 of its 4x4 grid.
    row = [0.5, 0.25, np.log(2.0), 0.0, 0.5, 0.8, 0.2]
    model = constant_head_model(tmp_path / "yolox.onnx", yolox_head(CELLS_64, {70: row}, 2), metadata=NAMES)
    det = OnnxDetector(model, layout="yolox")
    assert det.spec == InputSpec(64, 64, "letterbox", "bgr", "raw", pad=114, align="top-left")
    cands = det(WIDE)
    # centre ((0.5 + 2)·16, (0.25 + 1)·16) = (40, 20), size (2·16, 1·16): input box [24, 12, 56, 28];
    # the 128x64 image is scaled by 0.5 into the top 32 rows, so the original box is twice that.
    np.testing.assert_allclose(cands.boxes[70], [48, 24, 112, 56], atol=1e-4)
    np.testing.assert_allclose(cands.probs[70], [0.5 * 0.8, 0.5 * 0.2], atol=1e-6)
    # Row 0 (stride 8, cell 0, raw zeros): centre (0, 0), size 8x8, clipped to the image.
    np.testing.assert_allclose(cands.boxes[0], [0, 0, 8, 8], atol=1e-4)


def test_a_raw_yolox_head_is_never_guessed(tmp_path):
    model = constant_head_model(tmp_path / "yolox.onnx", yolox_head(CELLS_64, {}, 2))
    assert OnnxDetector(model).layout == "yolov5"                         # the same shape
    stated = constant_head_model(tmp_path / "meta.onnx", yolox_head(CELLS_64, {}, 2), metadata={"layout": "yolox"})
    assert OnnxDetector(stated).layout == "yolox"


def test_a_grid_that_does_not_fit_the_input_is_named(tmp_path):
    model = constant_head_model(tmp_path / "odd.onnx", yolox_head((60,), {}, 2))
    det = OnnxDetector(model, layout="yolox")
    with pytest.raises(InputError, match=r"odd.onnx: 60 candidates, but the yolox grids of strides 8, 16, 32 "
                                         r"over a 64x64 input have 84"):
        det(SQUARE)


def test_nanodet_expects_each_side_over_its_bins_from_the_cell_centre(tmp_path):
    # Row 19: stride 8, row 2, column 3, centre (28, 20). Left: all 8 bins alike, expectation 3.5;
    # top: bins 1 and 3, 2; right: bin 0; bottom: bin 4. Times the stride: 28, 16, 0, 32.
    # Row 83: stride 32, row 1, column 1, centre (48, 48); left bin 1, bottom halfway 0-1: 32 and 16.
    rows = {19: (one_hot_logits([], [1, 3], 0, 4), [0.7, 0.1]),
            83: (one_hot_logits(1, 0, 0, [0, 1]), [0.2, 0.9])}
    model = constant_head_model(tmp_path / "nanodet.onnx", gfl_heads(CELLS_64, 2, rows, "pairs"), metadata=NAMES)
    det = OnnxDetector(model)
    assert det.layout == "nanodet" and det.num_classes == 2 and det.class_names == ("person", "car")
    assert det.spec == InputSpec(64, 64, "letterbox", "bgr", "raw", pad=0, align="center")
    cands = det(SQUARE)
    np.testing.assert_allclose(cands.boxes[19], [0, 4, 28, 52], atol=1e-4)
    np.testing.assert_allclose(cands.boxes[83], [16, 48, 48, 64], atol=1e-4)
    np.testing.assert_allclose(cands.probs[[19, 83]], [[0.7, 0.1], [0.2, 0.9]], atol=1e-6)   # sigmoids as they are


def test_picodet_has_a_fourth_stride_and_its_outputs_grouped(tmp_path):
    # Row 82: stride 32, row 1, column 0, centre (16, 48); left 0, top 32, right halfway 0-1 (16),
    # bottom 0: input box [16, 16, 32, 48]; a plain resize of 128x64 halves x.
    rows = {82: (one_hot_logits(0, 1, [0, 1], 0), [0.3, 0.6])}
    model = constant_head_model(tmp_path / "picodet.onnx", gfl_heads(CELLS_64_PICODET, 2, rows, "grouped"),
                                metadata=NAMES)
    det = OnnxDetector(model)
    assert det.layout == "picodet" and det.num_classes == 2
    assert det.spec == InputSpec(64, 64, "resize", "rgb", "unit", (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
    cands = det(WIDE)
    assert len(cands) == sum(CELLS_64_PICODET)
    np.testing.assert_allclose(cands.boxes[82], [32, 16, 64, 48], atol=1e-4)
    np.testing.assert_allclose(cands.probs[82], [0.3, 0.6], atol=1e-6)


def _shapes(cells, classes, order):
    return [a.shape for a in gfl_heads(cells, classes, {}, order)]


def test_gfl_heads_are_recognised_by_the_set_of_their_output_shapes():
    nanodet = _shapes(CELLS_64, 80, "pairs")
    assert resolve_layout(nanodet, None, 0).name == "nanodet"
    assert resolve_layout(nanodet[::-1], None, 80).name == "nanodet"          # any order
    assert resolve_layout(_shapes(CELLS_64_PICODET, 80, "grouped"), None, 0).name == "picodet"
    with pytest.raises(InputError, match="does not fit layout 'picodet'"):
        resolve_layout(nanodet, "picodet", 0)
    with pytest.raises(InputError, match="does not fit layout 'nanodet'"):
        resolve_layout((1, 2100, 112), "nanodet", 0)
    with pytest.raises(InputError, match="matches none of the known layouts"):
        resolve_layout(_shapes(CELLS_64, 32, "pairs"), None, 0)              # 32 classes: which is which?
    with pytest.raises(InputError, match="matches none of the known layouts"):
        resolve_layout(nanodet, None, 11)                                      # 80 classes, 11 names


def test_multi_output_heads_with_symbolic_shapes_are_probed(tmp_path):
    heads = gfl_heads(CELLS_64, 2, {}, "pairs")
    det = OnnxDetector(constant_head_model(tmp_path / "dyn.onnx", heads, dynamic=True, metadata={"imgsz": "64"}))
    assert det.layout == "nanodet" and len(det(SQUARE)) == sum(CELLS_64)


def _old_preprocess(image, spec):
    """The pre-processing before InputSpec had scale, mean/std, pad and alignment (the oracle)."""
    import cv2

    h, w = image.shape[:2]
    if spec.resize == "letterbox":
        r = min(spec.height / h, spec.width / w)
        nw, nh = int(round(w * r)), int(round(h * r))
        pad_x, pad_y = (spec.width - nw) / 2, (spec.height - nh) / 2
        resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else image
        top, left = int(round(pad_y - 0.1)), int(round(pad_x - 0.1))
        canvas = np.full((spec.height, spec.width, 3), 114, dtype=np.uint8)
        canvas[top:top + nh, left:left + nw] = resized
    else:
        canvas = cv2.resize(image, (spec.width, spec.height), interpolation=cv2.INTER_LINEAR)
    if spec.channels == "rgb":
        canvas = canvas[..., ::-1]
    tensor = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32)
    tensor *= 1.0 / 255.0
    return tensor


@pytest.mark.parametrize("resize", ["letterbox", "resize"])
@pytest.mark.parametrize("channels", ["rgb", "bgr"])
def test_the_earlier_layouts_get_the_very_same_tensor(resize, channels):
    image = np.random.default_rng(3).integers(0, 256, (75, 131, 3), dtype=np.uint8)
    spec = InputSpec(64, 96, resize, channels)
    np.testing.assert_array_equal(preprocess(image, spec)[0], _old_preprocess(image, spec))


def test_scale_mean_std_pad_and_alignment_are_honoured():
    image = np.zeros((64, 128, 3), np.uint8)
    image[:] = (10, 20, 30)                                               # BGR
    raw, transform = preprocess(image, InputSpec(64, 64, "letterbox", "bgr", "raw", pad=114, align="top-left"))
    assert (transform.pad_x, transform.pad_y, transform.scale_x) == (0, 0, 0.5)
    np.testing.assert_array_equal(raw[0, :, :32], np.broadcast_to(np.array([10, 20, 30.0])[:, None, None], (3, 32, 64)))
    assert (raw[0, :, 32:] == 114).all()
    centred, transform = preprocess(image, InputSpec(64, 64, "letterbox", "bgr", "raw", pad=0))
    assert transform.pad_y == 16 and (centred[0, :, :16] == 0).all() and (centred[0, 0, 16:48] == 10).all()
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    normal, _ = preprocess(image, InputSpec(64, 64, "resize", "rgb", "unit", mean, std))
    expected = (np.array([30, 20, 10]) / 255 - np.array(mean)) / np.array(std)   # RGB order
    np.testing.assert_allclose(normal[0, :, 5, 7], expected, rtol=1e-6)


def _model(tmp_path, metadata, name="m.onnx"):
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]), np.array([[0.1, 0.9]]))
    return constant_head_model(tmp_path / name, head, metadata={"names": "['car', 'person']", **metadata})


def test_the_model_metadata_states_its_pre_processing(tmp_path):
    model = _model(tmp_path, {"preprocess": "resize", "preprocess.channels": "bgr", "preprocess.scale": "raw",
                              "preprocess.mean": "[1, 2, 3]", "preprocess.std": "(4, 5, 6)", "preprocess.pad": "0",
                              "preprocess.align": "top-left", "channels": "3"})  # an exporter's own key: ignored
    assert OnnxDetector(model).spec == InputSpec(64, 64, "resize", "bgr", "raw", (1, 2, 3), (4, 5, 6), 0, "top-left")


@pytest.mark.parametrize("key, value, expected", [
    ("preprocess.pad", "300", "an integer in"), ("preprocess.std", "[1, 0, 1]", "all > 0"),
    ("preprocess.scale", "half", "'unit' or 'raw'"), ("preprocess.mean", "__import__('os')", "3 numbers"),
    ("preprocess", "crop", "'letterbox' or 'resize'"), ("preprocess.align", "left", "'center' or 'top-left'"),
])
def test_bad_pre_processing_in_the_metadata_names_the_file_and_key(tmp_path, key, value, expected):
    model = _model(tmp_path, {key: value})
    with pytest.raises(InputError, match=rf"m.onnx: pre-processing key '{key}': expected .*{expected}") as info:
        OnnxDetector(model)
    assert str(model) in str(info.value)


def _manifest(tmp_path, members, **extra):
    path = tmp_path / "ensemble.json"
    path.write_text(json.dumps({"format": "sotif-ensemble/1", "classes": ["car", "person"], "members": members,
                                **extra}))
    return path


def test_manifest_entries_state_each_members_layout_and_pre_processing(tmp_path):
    _model(tmp_path, {"preprocess.pad": "0"})
    yolox = constant_head_model(tmp_path / "x.onnx", yolox_head(CELLS_64, {}, 2), metadata=NAMES)
    path = _manifest(tmp_path, [
        {"onnx": "m.onnx"},
        {"onnx": "m.onnx", "preprocess": {"scale": "raw", "mean": [1, 2, 3]}},
        {"onnx": yolox.name, "layout": "yolox"},
    ], layout="ultralytics")
    with Ensemble.from_manifest(path) as ensemble:
        first, second, third = ensemble.members
        assert first.spec == InputSpec(64, 64, "letterbox", "rgb", pad=0)               # metadata over layout
        assert second.spec == InputSpec(64, 64, "letterbox", "rgb", "raw", (1, 2, 3), pad=0)   # manifest over both
        assert second is not first and first.layout == second.layout == "ultralytics" and third.layout == "yolox"
        assert ensemble(SQUARE).detected.tolist() == [2]


@pytest.mark.parametrize("entry, expected", [
    ({"onnx": "m.onnx", "preprocess": {"pad": -1}}, r"members\[1\].preprocess.pad'"),
    ({"onnx": "m.onnx", "preprocess": {"colour": "rgb"}},
     r"unknown pre-processing key 'members\[1\].preprocess.colour'"),
    ({"onnx": "m.onnx", "layout": "yolo9"}, r"members\[1\].layout: unknown layout 'yolo9'"),
    ({"onnx": "m.onnx", "preprocess": "letterbox"}, r"members\[1\].preprocess must be an object"),
])
def test_bad_manifest_entries_name_the_manifest_and_key(tmp_path, entry, expected):
    _model(tmp_path, {})
    path = _manifest(tmp_path, [{"onnx": "m.onnx"}, entry])
    with pytest.raises(InputError, match=expected) as info:
        Ensemble.from_manifest(path)
    assert str(info.value).startswith(f"{path}: ")


def test_a_manifest_states_layout_and_pre_processing_only_where_given(tmp_path):
    from sotif.data.manifest import load_manifest

    _model(tmp_path, {})
    manifest = load_manifest(_manifest(tmp_path, [{"onnx": "m.onnx"},
                                                  {"onnx": "m.onnx", "layout": "yolov5", "preprocess": {"pad": 0}}]))
    saved = json.loads(manifest.save(tmp_path / "again.json").read_text())
    assert saved["members"][0] == {"onnx": "m.onnx", "seed": None, "weights": None, "metrics": {}}
    assert saved["members"][1]["layout"] == "yolov5" and saved["members"][1]["preprocess"] == {"pad": 0}
    assert manifest.member_layout(0) is None and manifest.member_layout(1) == "yolov5"


class _Recording(Detector):
    """A member that records the tensor it was given."""

    class_names = ("car", "person")

    def __init__(self, name, spec):
        self.name, self.spec, self.seen = name, spec, []

    def candidates(self, tensor, transform, member=0, name=None, min_score=0.0):
        from sotif.quantify.types import MemberDetections

        self.seen.append(tensor)
        return MemberDetections.empty(2, member, name or self.name)


def test_members_with_equal_specs_share_one_tensor_and_others_get_their_own():
    same = InputSpec(32, 32, "letterbox", "bgr", "raw", pad=114, align="top-left")
    members = [_Recording("a", same), _Recording("b", InputSpec(32, 32, "letterbox", "bgr", "raw", align="top-left")),
               _Recording("c", InputSpec(32, 32, "letterbox", "bgr", "raw", pad=0, align="top-left"))]
    with Ensemble(members) as ensemble:
        ensemble(np.full((16, 32, 3), 200, np.uint8))
    a, b, c = (m.seen[0] for m in members)
    assert a is b and c is not a
    assert a[0, 0, -1, 0] == 114 and c[0, 0, -1, 0] == 0 and a[0, 0, 0, 0] == 200

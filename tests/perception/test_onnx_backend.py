import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head, yolov5_head

from sotif import InputError
from sotif.perception.backends.onnx import InputSpec, OnnxDetector, preprocess
from sotif.perception.classmap import ClassMap
from sotif.perception.ensemble import Ensemble


def test_ultralytics_layout_decodes_letterboxed_boxes_back_to_the_image(tmp_path):
    # A 64x64 letterbox of a 128x64 (w x h) image: scale 0.5, 16 px of padding top and bottom.
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]), np.array([[0.1, 0.9, 0.3]]))
    path = constant_head_model(tmp_path / "u.onnx", head, metadata={"names": "{0: 'car', 1: 'person', 2: 'cone'}"})
    det = OnnxDetector(path)
    assert det.layout == "ultralytics" and det.class_names == ("car", "person", "cone")
    assert det.spec == InputSpec(64, 64, "letterbox", "rgb")
    cands = det(np.zeros((64, 128, 3), np.uint8))
    np.testing.assert_allclose(cands.boxes, [[44, 22, 84, 42]], atol=1e-6)
    np.testing.assert_allclose(cands.probs, [[0.1, 0.9, 0.3]], atol=1e-6)


def test_yolov5_layout_multiplies_objectness_into_every_class(tmp_path):
    head = yolov5_head(np.array([[32.0, 32.0, 8.0, 8.0], [10, 10, 4, 4]]), np.array([0.5, 0.9]),
                       np.array([[0.8, 0.2], [0.1, 1.0]]))
    det = OnnxDetector(constant_head_model(tmp_path / "v5.onnx", head))
    assert det.layout == "yolov5" and det.num_classes == 2
    cands = det(np.zeros((64, 64, 3), np.uint8))
    np.testing.assert_allclose(cands.probs, [[0.4, 0.1], [0.09, 0.9]], atol=1e-6)
    np.testing.assert_allclose(cands.boxes[0], [28, 28, 36, 36], atol=1e-6)


def test_fastestdet_grid_layout(tmp_path):
    c, g = 2, 4
    head = np.zeros((1, 5 + c, g, g), np.float32)
    head[0, 0, 1, 2] = 0.8                                   # objectness at row 1, column 2
    head[0, 3:5] = 0.0                                       # sigmoid(0) = half the image
    head[0, 5, :, :] = 0.25
    head[0, 6, :, :] = 0.75
    det = OnnxDetector(constant_head_model(tmp_path / "fd.onnx", head, imgsz=32))
    assert det.layout == "fastestdet" and det.spec.resize == "resize" and det.spec.channels == "bgr"
    cands = det(np.zeros((100, 200, 3), np.uint8))
    cell = 1 * g + 2
    np.testing.assert_allclose(cands.boxes[cell], [(2 / 4) * 200 - 50, (1 / 4) * 100 - 25, 150, 50], atol=1e-4)
    np.testing.assert_allclose(cands.probs[cell], [0.8 ** 0.6 * 0.25 ** 0.4, 0.8 ** 0.6 * 0.75 ** 0.4], atol=1e-6)


def test_dynamic_shapes_are_probed(tmp_path):
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]] * 9), np.full((9, 3), 0.5))
    det = OnnxDetector(constant_head_model(tmp_path / "dyn.onnx", head, dynamic=True, metadata={"imgsz": "[64, 64]"}))
    assert det.layout == "ultralytics" and det.num_classes == 3 and det.spec.height == 64


def test_torch_module_exported_with_the_ultralytics_layout(tmp_path):
    torch = pytest.importorskip("torch")

    class TinyHead(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 4 + 2, kernel_size=8, stride=8)

        def forward(self, x):
            y = self.conv(x).flatten(2)                       # (B, 6, N)
            boxes = torch.sigmoid(y[:, :4]) * 64
            return torch.cat([boxes, torch.sigmoid(y[:, 4:])], dim=1)

    torch.manual_seed(0)
    model = TinyHead().eval()
    path = tmp_path / "tiny.onnx"
    torch.onnx.export(model, torch.zeros(1, 3, 64, 64), str(path), input_names=["images"],
                      output_names=["output0"], dynamo=False)
    det = OnnxDetector(path)
    assert det.layout == "ultralytics" and det.num_classes == 2
    image = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    tensor, _ = preprocess(image, det.spec)
    with torch.no_grad():
        expected = model(torch.from_numpy(tensor))[0].numpy().T
    cands = det(image)
    np.testing.assert_allclose(cands.probs, expected[:, 4:], atol=1e-5)


@pytest.mark.parametrize("shape", [(1, 7), (1, 3, 4), (2, 2, 2, 2, 2)])
def test_unknown_layout_is_refused(tmp_path, shape):
    path = constant_head_model(tmp_path / "odd.onnx", np.zeros(shape, np.float32))
    with pytest.raises(InputError, match="matches none of the known layouts|does not fit"):
        OnnxDetector(path)


def test_zero_byte_and_non_onnx_models(tmp_path):
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        OnnxDetector(empty)
    junk = tmp_path / "junk.onnx"
    junk.write_text("definitely not a protobuf")
    with pytest.raises(InputError, match="not a loadable ONNX model") as info:
        OnnxDetector(junk)
    assert str(junk) in str(info.value)
    with pytest.raises(InputError, match="not found"):
        OnnxDetector(tmp_path / "missing.onnx")


def test_coco_to_pesotif_class_map():
    coco = ["person", "bicycle", "car", "motorcycle", "bus", "train", "truck", "traffic light", "stop sign", "dog"]
    cmap = ClassMap.by_name(coco, ["car", "bus", "truck", "train", "bike", "motor", "person", "rider",
                                   "traffic_sign", "traffic_light", "traffic_cone"])
    described = cmap.describe()
    assert described["bike"] == ["bicycle"] and described["motor"] == ["motorcycle"]
    assert described["traffic_sign"] == ["stop sign"] and described["rider"] == [] and described["traffic_cone"] == []
    probs = np.zeros((1, len(coco)))
    probs[0, [0, 1, 9]] = [0.7, 0.4, 0.9]
    np.testing.assert_allclose(cmap.apply(probs), [[0, 0, 0, 0, 0.4, 0, 0.7, 0, 0, 0, 0]])


def test_ensemble_of_one_model_listed_three_times(tmp_path):
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]), np.array([[0.1, 0.9, 0.3]]))
    path = constant_head_model(tmp_path / "u.onnx", head)
    with Ensemble.from_paths([path] * 3) as ensemble:
        objects = ensemble(np.zeros((64, 64, 3), np.uint8))
    assert len(objects) == 1 and objects.detected[0] == 3 and objects.members == 3
    assert ensemble.member_names[2].startswith("member 2")


def test_ensemble_members_with_different_class_counts(tmp_path):
    a = constant_head_model(tmp_path / "a.onnx", ultralytics_head(np.ones((1, 4)), np.full((1, 3), 0.5)))
    b = constant_head_model(tmp_path / "b.onnx", ultralytics_head(np.ones((1, 4)), np.full((1, 5), 0.5)))
    with pytest.raises(InputError, match="b.onnx"):
        Ensemble.from_paths([a, b])


def test_member_returning_nan_is_named(tmp_path):
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]), np.array([[np.nan, 0.9]]))
    path = constant_head_model(tmp_path / "nan.onnx", head)
    with Ensemble.from_paths([path, path]) as ensemble, \
            pytest.raises(InputError, match=r"member 0 \(.*nan.onnx\).*NaN"):
        ensemble(np.zeros((64, 64, 3), np.uint8))


def test_tolerant_run_turns_member_failures_into_faults(tmp_path):
    import time as _time

    good = constant_head_model(tmp_path / "g.onnx", ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]),
                                                                     np.array([[0.1, 0.9]])))
    bad = constant_head_model(tmp_path / "nan.onnx", ultralytics_head(np.ones((1, 4)), np.array([[np.nan, 0.5]])))
    ensemble = Ensemble.from_paths([good, bad, good])
    slow = ensemble.members[2]

    class Slow:
        spec, class_names, name = slow.spec, slow.class_names, slow.name

        def candidates(self, *args):
            _time.sleep(0.5)
            return slow.candidates(*args)

    ensemble.members[2] = Slow()
    dets, faults = ensemble.tolerant_member_candidates(np.zeros((64, 64, 3), np.uint8), deadline_s=0.2)
    assert [f.kind for f in faults] == ["invalid_output", "deadline"]
    assert [len(d) for d in dets] == [1, 0, 0]
    objects = ensemble.merge(dets)
    assert objects.detected.tolist() == [1] and objects.penalized_entropy[0] == pytest.approx(objects.entropy[0] * 1.2)


def test_boxes_are_clipped_to_the_image(tmp_path):
    head = ultralytics_head(np.array([[2.0, 60.0, 20.0, 30.0]]), np.array([[0.9, 0.1]]))
    det = OnnxDetector(constant_head_model(tmp_path / "edge.onnx", head))
    box = det(np.zeros((64, 64, 3), np.uint8)).boxes[0]
    np.testing.assert_allclose(box, [0.0, 45.0, 12.0, 64.0])

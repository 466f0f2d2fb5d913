"""The committed built-in ensemble: what `sotif detect` and `make demo` run on a fresh machine."""

import numpy as np

from sotif.data.manifest import load_manifest
from sotif.perception.backends.onnx import OnnxDetector
from sotif.perception.ensemble import Ensemble, builtin_manifest_path
from sotif.quantify.nms import box_iou
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.synth.camera import Camera
from sotif.synth.render import render_frame
from sotif.synth.world import Actor, EgoPose

MAX_MEMBER_BYTES = 3_000_000


def test_builtin_manifest_lists_five_small_ultralytics_members():
    manifest = load_manifest(builtin_manifest_path())
    assert [m.seed for m in manifest.members] == [0, 1, 2, 3, 4]
    assert manifest.classes == list(PESOTIF_CLASSES) and manifest.layout == "ultralytics"
    for path in manifest.member_paths():
        assert path.stat().st_size <= MAX_MEMBER_BYTES
        det = OnnxDetector(path)
        assert det.class_names == PESOTIF_CLASSES
        assert [det.spec.height, det.spec.width] == manifest.image_size
        assert det.spec.resize == "resize" and det.spec.channels == "rgb"


def test_builtin_ensemble_sees_a_rendered_car():
    image, (label,) = render_frame(Camera(), EgoPose(), [Actor("car", 15.0, -1.75)], seed=0)
    ensemble = Ensemble.builtin()
    try:
        objects = ensemble(image)
    finally:
        ensemble.close()
    cars = objects.select(np.flatnonzero(objects.labels == PESOTIF_CLASSES.index("car")))
    assert len(cars) >= 1
    best = cars.boxes[np.argmax(cars.confidence)]
    assert box_iou(best, np.array(label.box))[0, 0] > 0.5


def test_the_committed_model_card_is_what_its_manifest_renders():
    from sotif.training.builtin import model_card

    path = builtin_manifest_path()
    assert model_card(load_manifest(path)) == (path.parent / "README.md").read_text(encoding="utf-8")

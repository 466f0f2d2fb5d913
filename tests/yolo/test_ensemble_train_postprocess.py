"""`sotif ensemble train` writes the post-processing its ensemble should run at into the manifest."""

from __future__ import annotations

from yolo_builders import requires_ultralytics

from sotif.data.manifest import load_manifest

pytestmark = requires_ultralytics


def test_a_trained_manifest_names_its_post_processing(tiny_ensemble):
    postprocess = load_manifest(tiny_ensemble / "ensemble.json").postprocess
    assert set(postprocess) == {"conf_threshold", "iou_threshold", "affinity_threshold"}
    assert postprocess["conf_threshold"] == 0.25 and postprocess["iou_threshold"] == 0.45
    assert 0.0 <= postprocess["affinity_threshold"] <= 1.0

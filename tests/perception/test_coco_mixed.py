"""The shipped real-image ensemble ``coco-mixed``: four public COCO-80 detectors of four head
layouts, each with its own pre-processing, and their coco128 mAP through sotif's pipeline."""

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from sotif import InputError
from sotif.data.manifest import load_manifest
from sotif.evaluation.members import member_maps, training_ground_truth
from sotif.evaluation.pesotif import detect_dataset
from sotif.perception.ensemble import Ensemble, PostprocessConfig, builtin_manifest_path, shipped_manifest_path
from sotif.quantify.nms import box_iou

COCO128_YAML = Path(__file__).resolve().parents[2] / "examples" / "coco128.yaml"
# mAP50 on coco128 in ../shared/models/README.md (each model's own decoding); FastestDet: ours.
README_MAP50 = {"yolox_nano.onnx": 0.50, "nanodet_m.onnx": 0.49, "picodet_s_320_coco.onnx": 0.54,
                "fastestdet.onnx": 0.32}
LAYOUTS = ["yolox", "nanodet", "picodet", "fastestdet"]


@pytest.fixture(scope="module")
def manifest():
    return load_manifest(shipped_manifest_path("coco-mixed"))


def test_the_shipped_ensemble_opens_by_name_with_each_members_layout(manifest):
    with Ensemble.named("coco-mixed") as ensemble:
        assert [m.layout for m in ensemble.members] == LAYOUTS
        assert len(ensemble.class_names) == 80 and ensemble.class_names[3] == "motorcycle"
        assert all(m.class_names == ensemble.class_names for m in ensemble.members)
        assert len({m.spec for m in ensemble.members}) == 4
        specs = {m.layout: m.spec for m in ensemble.members}
    assert (specs["yolox"].scale, specs["yolox"].align, specs["yolox"].pad) == ("raw", "top-left", 114)
    assert (specs["nanodet"].resize, specs["nanodet"].pad, specs["nanodet"].channels) == ("letterbox", 0, "bgr")
    assert (specs["picodet"].resize, specs["picodet"].channels, specs["picodet"].std) == (
        "resize", "rgb", (0.229, 0.224, 0.225))
    assert [m.layout for m in manifest.members] == LAYOUTS                  # named in the manifest, not guessed


def test_the_shipped_files_are_what_the_manifest_and_model_card_say(manifest):
    folder = manifest.path.parent
    card = (folder / "README.md").read_text(encoding="utf-8")
    for entry, path in zip(manifest.members, manifest.member_paths()):
        data = path.read_bytes()
        assert entry.metrics["size_bytes"] == len(data)
        assert entry.metrics["sha256"] == hashlib.sha256(data).hexdigest()
        source = manifest.recipe["sources"][entry.onnx]
        assert (folder / source["license_file"]).is_file() and source["license"] in ("Apache-2.0", "BSD-3-Clause")
        assert f"`{entry.onnx}`" in card and f"{entry.metrics['coco128_map50']:.3f}" in card
    assert sum(p.stat().st_size for p in folder.iterdir()) < 13_000_000


def test_shipped_ensembles_by_name():
    assert builtin_manifest_path() == shipped_manifest_path("builtin")
    with Ensemble.named("builtin") as ensemble:
        assert len(ensemble) == 5
    with pytest.raises(InputError, match="no shipped ensemble 'coco'; choose from builtin, coco-mixed"):
        Ensemble.named("coco")


def _alone(manifest, entry, config):
    """One member as published: its own scores, without the manifest's calibration."""
    raw = dataclasses.replace(entry, calibration={})
    return Ensemble.from_manifest(dataclasses.replace(manifest, members=[raw]), config=config)


@pytest.fixture(scope="module")
def coco128(shared_dir):
    from sotif.data.train_data import read_training_data

    return training_ground_truth(read_training_data(COCO128_YAML))


@pytest.mark.parametrize("member", range(4))
def test_each_member_finds_the_large_labelled_objects_of_coco128(manifest, coco128, member):
    from sotif.data.sources import read_image

    frames = coco128.frames[:12]
    with _alone(manifest, manifest.members[member], PostprocessConfig()) as ensemble:
        found = total = 0
        for frame in frames:
            large = (frame.boxes[:, 2] - frame.boxes[:, 0]) * (frame.boxes[:, 3] - frame.boxes[:, 1]) >= (
                0.05 * frame.width * frame.height)
            dets = ensemble.member_detections(read_image(frame.source))[0]
            for box, label in zip(frame.boxes[large], frame.labels[large]):
                total += 1
                same = dets.labels == label
                found += bool(same.any() and box_iou(box[None], dets.boxes[same]).max() >= 0.5)
    assert total >= 10 and found >= 0.6 * total, f"{found} of {total} large labelled objects"


@pytest.mark.slow
@pytest.mark.parametrize("member", range(4))
def test_coco128_map50_of_each_member_is_the_published_figure(manifest, coco128, member):
    entry = manifest.members[member]
    # The usual mAP settings (as sotif.evaluation.members.score_member): every candidate that could
    # raise the precision-recall curve.
    with _alone(manifest, entry, PostprocessConfig(conf_threshold=0.001, iou_threshold=0.6)) as ensemble:
        assert ensemble.class_names == coco128.class_names
        members, _, problems = detect_dataset(ensemble, coco128)
        scores = member_maps(coco128, members, ensemble.class_names)[0]
    assert not problems
    assert abs(scores["mAP50"] - README_MAP50[entry.onnx]) <= 0.02, scores
    assert np.isclose(scores["mAP50"], entry.metrics["coco128_map50"], atol=0.001)      # what the card says
    assert np.isclose(scores["mAP50_95"], entry.metrics["coco128_map50_95"], atol=0.001)

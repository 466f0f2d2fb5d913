import json

import numpy as np
import pytest

from sotif.data.datasets import read_dataset
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.synth.camera import Camera
from sotif.synth.dataset import frame_rng, generate_dataset, sample_frame
from sotif.synth.labels import CocoWriter, ObjectLabel, yolo_lines
from sotif.synth.scenes import profile


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "split"
    summary = generate_dataset(out, 8, seed=4, size=(320, 192))
    return out, summary


def test_layout_mirrors_pesotif(split):
    out, summary = split
    assert (out / "classes.txt").read_text().split() == list(PESOTIF_CLASSES)
    assert summary["frames"] == 8 and not summary["failed"]
    for category, count in summary["categories"].items():
        assert category.split("/")[0] in ("Environment", "Object", "Normal")
        assert len(list((out / "images" / category).glob("*.jpg"))) == count
        assert len(list((out / "labels" / category).glob("*.txt"))) == count


def test_labels_round_trip_through_yolo_and_coco(split):
    out, _ = split
    camera = Camera().scaled(320, 192)
    expected = {}
    for i in range(8):
        frame = sample_frame(camera, profile("test"), frame_rng(4, i))
        expected[f"{frame.category}/{i}.jpg"] = frame.labels
    for reader_input in (out, out / "images" / "annotations.json"):
        gt = read_dataset(reader_input)
        assert sorted(f.name for f in gt.frames) == sorted(expected)
        for f in gt.frames:
            labels = expected[f.name]
            assert f.category == f.name.rsplit("/", 1)[0]
            np.testing.assert_allclose(f.boxes, np.array([lab.box for lab in labels]).reshape(-1, 4), atol=2e-3)
            assert f.labels.tolist() == [lab.cls for lab in labels]
            assert f.key.tolist() == [lab.key for lab in labels]


def test_coco_carries_what_the_renderer_knows(split):
    out, _ = split
    data = json.loads((out / "images" / "annotations.json").read_text())
    assert [c["name"] for c in data["categories"]][:3] == ["car", "bus", "truck"]
    ann = data["annotations"][0]
    assert {"distance", "visible", "degradation", "key", "bbox", "category_id"} <= ann.keys()
    assert all("triggers" in im for im in data["images"])


def test_yolo_line_format():
    lab = ObjectLabel(cls=10, box=(10.0, 20.0, 30.0, 60.0), key=True)
    assert yolo_lines([lab], 100, 200) == ["10 0.200000 0.200000 0.200000 0.200000 1"]


def test_coco_writer_is_atomic(tmp_path):
    w = CocoWriter(tmp_path / "a.json")
    w.add("x/1.jpg", 10, 10, [ObjectLabel(0, (1, 1, 5, 5), False)])
    w.save()
    assert not list(tmp_path.glob("*.tmp"))
    assert json.loads((tmp_path / "a.json").read_text())["annotations"][0]["bbox"] == [1, 1, 4, 4]

import numpy as np
import pytest
from eval_builders import write_coco, write_image, write_yolo_frame

from sotif.data.datasets import read_coco_dataset, read_dataset, read_yolo_dataset
from sotif.errors import InputError


def test_yolo_boxes_keys_and_taxonomy(tiny_yolo):
    gt = read_dataset(tiny_yolo)
    assert gt.class_names == ("a", "b", "c")
    by_name = {f.name: f for f in gt.frames}
    natural = by_name["Env/Rain/Natural/1.png"]
    assert natural.category == "Env/Rain/Natural"
    assert (natural.width, natural.height) == (100, 50)
    # 0.5 0.5 0.2 0.4 on 100x50 -> centre (50, 25), size (20, 20)
    np.testing.assert_allclose(natural.boxes[0], [40, 15, 60, 35])
    np.testing.assert_allclose(natural.boxes[1], [0, 5, 20, 15])
    assert natural.labels.tolist() == [0, 2]
    assert natural.key.tolist() == [False, True]
    # An image without a label file has no objects.
    assert len(by_name["Env/Rain/Handcraft/1.png"]) == 0
    assert gt.problems == []


def test_label_without_image_is_reported(tiny_yolo):
    orphan = tiny_yolo / "labels" / "Env" / "orphan.txt"
    orphan.write_text("0 0.5 0.5 0.1 0.1 0\n")
    gt = read_dataset(tiny_yolo)
    assert len(gt.frames) == 2
    assert [p.source for p in gt.problems] == [str(orphan)]
    assert "no image" in gt.problems[0].message


@pytest.mark.parametrize("line, words", [
    ("0 0.5 0.5 0.1", "expected 6 columns"),
    ("0 0.5 0.5 0.1 0.1 0 1", "got 7"),
    ("11 0.5 0.5 0.1 0.1 0", "class index 11"),
    ("3 0.5 0.5 0.1 0.1 0", "class index 3 outside 0..2"),
    ("0 1.5 0.5 0.1 0.1 0", "[0, 1]"),
    ("0 0.5 -0.1 0.1 0.1 0", "[0, 1]"),
    ("0 0.5 0.5 0.1 0.1 2", "key flag"),
    ("0 0.5 0.5 x 0.1 0", "non-numeric"),
])
def test_bad_label_line_names_file_and_line(tiny_yolo, line, words):
    label = tiny_yolo / "labels" / "Env" / "Rain" / "Natural" / "1.txt"
    label.write_text("0 0.5 0.5 0.2 0.4 0\n" + line + "\n")
    with pytest.raises(InputError) as err:
        read_dataset(tiny_yolo)
    assert str(err.value).startswith(f"{label}:2: ")
    assert words in str(err.value)
    lenient = read_dataset(tiny_yolo, lenient=True)
    assert [f.name for f in lenient.frames] == ["Env/Rain/Handcraft/1.png"]
    assert [(p.source, p.line) for p in lenient.problems] == [(str(label), 2)]


def test_unreadable_image(tiny_yolo):
    broken = tiny_yolo / "images" / "Env" / "broken.jpg"
    broken.write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match=f"^{broken}: unreadable image"):
        read_dataset(tiny_yolo)
    lenient = read_dataset(tiny_yolo, lenient=True)
    assert len(lenient.frames) == 2 and lenient.problems[0].source == str(broken)


def test_missing_classes_txt_defaults_to_pesotif(tmp_path):
    write_yolo_frame(tmp_path, "x/1", ["10 0.5 0.5 0.1 0.1 1"])
    gt = read_yolo_dataset(tmp_path)
    assert len(gt.class_names) == 11 and gt.frames[0].labels.tolist() == [10]


def _coco(tmp_path, annotations, flag="uncertain"):
    write_image(tmp_path / "Object" / "Common" / "1.png", 80, 40)
    write_image(tmp_path / "2.png", 80, 40)
    anns = annotations if annotations is None else [{**a, **({flag: a.pop("_f")} if "_f" in a else {})}
                                                    for a in annotations]
    return write_coco(tmp_path / "gt.json",
                      [{"id": 7, "file_name": "Object/Common/1.png", "width": 80, "height": 40},
                       {"id": 9, "file_name": "2.png", "width": 80, "height": 40}],
                      anns, [{"id": 3, "name": "car"}, {"id": 1, "name": "person"}])


@pytest.mark.parametrize("flag", ["uncertain", "key"])
def test_coco_reader(tmp_path, flag):
    path = _coco(tmp_path, [{"id": 1, "image_id": 7, "category_id": 1, "bbox": [10, 5, 20, 10], "_f": 1},
                            {"id": 2, "image_id": 7, "category_id": 3, "bbox": [0, 0, 5, 5], "_f": 0}], flag)
    gt = read_dataset(path)
    assert gt.class_names == ("car", "person")
    first, second = gt.frames  # sorted by name: "2.png" < "Object/..."
    assert second.name == "Object/Common/1.png" and second.category == "Object/Common"
    np.testing.assert_allclose(second.boxes, [[10, 5, 30, 15], [0, 0, 5, 5]])
    assert second.labels.tolist() == [1, 0] and second.key.tolist() == [True, False]
    assert len(first) == 0 and first.category == ""


def test_coco_missing_annotations_is_fatal(tmp_path):
    path = _coco(tmp_path, None)
    for lenient in (False, True):
        with pytest.raises(InputError, match=f"^{path}: COCO json has no 'annotations' list"):
            read_coco_dataset(path, lenient=lenient)


def test_coco_bad_annotation(tmp_path):
    path = _coco(tmp_path, [{"id": 5, "image_id": 7, "category_id": 99, "bbox": [1, 1, 2, 2], "_f": 0}])
    with pytest.raises(InputError, match="annotation id 5: category_id 99"):
        read_dataset(path)
    lenient = read_dataset(path, lenient=True)
    assert [f.name for f in lenient.frames] == ["2.png"] and len(lenient.problems) == 1


def test_pesotif_samples(shared_dir):
    gt = read_dataset(shared_dir / "data" / "pesotif-samples")
    assert len(gt.frames) == 73 and gt.problems == []
    assert len(gt.class_names) == 11
    assert {f.category for f in gt.frames} >= {"Environment/Rain/Natural", "Environment/Snow/Handcraft"}
    assert all(f.width > 0 and (f.boxes[:, 2] <= f.width).all() for f in gt.frames)

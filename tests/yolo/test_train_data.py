"""Dataset yaml and label checks (exit 2 naming file and line), staging, and ground truth from it."""

from __future__ import annotations

import os

import numpy as np
import pytest
import yaml
from yolo_builders import NAMES, SIZE, requires_ultralytics, write_dataset

from sotif.cli import main
from sotif.data.train_data import read_training_data, stage
from sotif.errors import InputError
from sotif.evaluation.members import training_ground_truth


@pytest.fixture
def data(tmp_path):
    return write_dataset(tmp_path / "ds", images=2)


def train_cli(data_yaml, tmp_path, model="tiny.yaml"):
    return main(["ensemble", "train", "--model", str(tmp_path / model), "--data", str(data_yaml),
                 "--out", str(tmp_path / "out"), "--members", "1", "--epochs", "1"])


def test_reads_the_generated_set(data):
    d = read_training_data(data)
    assert d.names == list(NAMES)
    assert [len(d.splits[s]) for s in ("train", "val")] == [2, 2]
    first = d.splits["train"][0]
    assert (first.width, first.height) == (SIZE, SIZE) and len(first.labels) == 2


def test_yaml_pointing_at_a_missing_folder(data, tmp_path, capsys):
    data.write_text("names: [a, b]\ntrain: images/train\nval: images/nowhere\n")
    assert train_cli(data, tmp_path) == 2
    err = capsys.readouterr().err
    assert f"{data}:3: " in err and "images/nowhere does not exist" in err
    assert not (tmp_path / "out").exists()


def test_yaml_path_key_to_a_missing_root(data, tmp_path, capsys):
    data.write_text("path: ../elsewhere\ntrain: images/train\nnames: [a, b]\n")
    assert train_cli(data, tmp_path) == 2
    assert f"{data}:1: path" in capsys.readouterr().err


@pytest.mark.parametrize("line, message", [
    ("0 0.5 0.5 0.2", "expected 5 columns (class cx cy w h) or 6 (with the key flag), found 4"),
    ("0 0.5 0.5 0.2 0.1 1 7", "found 7"),
    ("5 0.5 0.5 0.2 0.1", "class 5 is not an index below the 2 classes"),
    ("1.5 0.5 0.5 0.2 0.1", "class 1.5"),
    ("0 0.5 0.5 1.2 0.1", "normalised to [0, 1]"),
    ("0 0.5 0.5 0 0.1", "w, h > 0"),
    ("0 0.5 x 0.2 0.1", "non-numeric"),
])
def test_bad_label_line_names_file_and_line(data, tmp_path, capsys, line, message):
    label = data.parent / "labels" / "train" / "1.txt"
    label.write_text("1 0.5 0.5 0.2 0.2\n\n" + line + "\n")
    assert train_cli(data, tmp_path) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sotif: error: {label}:3: ") and message in err


@pytest.mark.parametrize("text, line, message", [
    ("train: images/train\nnames: {0: a, 2: c}\n", 2, "without gaps"),
    ("train: images/train\nnc: 3\nnames: [a, b]\n", 2, "nc is 3 but names lists 2"),
    ("train: images/train\nnames: []\n", 2, "non-empty list"),
])
def test_bad_names(data, text, line, message):
    data.write_text(text)
    with pytest.raises(InputError, match=message) as err:
        read_training_data(data)
    assert err.value.line == line and err.value.source == str(data)


def test_image_list_naming_a_missing_image(data):
    listing = data.parent / "train.txt"
    listing.write_text("images/train/0.png\nimages/train/gone.png\n")
    data.write_text("train: train.txt\nnames: [a, b]\n")
    with pytest.raises(InputError, match="gone.png does not exist") as err:
        read_training_data(data)
    assert (err.value.source, err.value.line) == (str(listing), 2)


def test_stage_links_images_and_rewrites_labels(data, tmp_path):
    label = data.parent / "labels" / "train" / "0.txt"
    label.write_text("1 0.5 0.5 0.25 0.5 1\n")  # PeSOTIF's sixth column is accepted and dropped
    data.write_text("train: images/train\nnames: [a, b]\n")  # no val: it defaults to train
    staged = stage(read_training_data(data), tmp_path / "stage")
    spec = yaml.safe_load(staged.read_text())
    assert os.path.isabs(spec["path"]) and spec["names"] == {0: "a", 1: "b"}
    images = sorted((staged.parent / "images" / "val").iterdir())
    assert len(images) == 2 and all(p.is_symlink() or p.is_file() for p in images)
    label = (staged.parent / "labels" / "train" / "000000_0.txt").read_text()
    assert label == "1 0.500000 0.500000 0.250000 0.500000\n"
    assert (data.parent / "labels").is_dir() and not list(data.parent.rglob("*.cache"))


def test_ground_truth_boxes_in_pixels(data):
    (data.parent / "labels" / "val" / "0.txt").write_text("1 0.5 0.25 0.5 0.25\n")
    frame = training_ground_truth(read_training_data(data), "val").frames[0]
    np.testing.assert_allclose(frame.boxes, [[16, 8, 48, 24]])
    assert frame.labels.tolist() == [1] and not frame.key.any()


@requires_ultralytics
def test_corrupt_image_is_bad_input_even_after_ultralytics_is_loaded(data, tmp_path, capsys):
    from sotif.training.torch_common import import_ultralytics

    import_ultralytics()  # it would otherwise turn PIL's error into an attempt to pip-install a plugin
    (data.parent / "images" / "train" / "1.png").write_bytes(b"not a png")
    assert train_cli(data, tmp_path) == 2
    assert "unreadable image" in capsys.readouterr().err

"""`sotif evaluate video --labels`: the label formats, their bad lines, per-frame warnings and the
confusion counts (sotif.evaluation.video)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from eval_builders import ensemble_objects

from sotif.cli import main
from sotif.errors import InputError
from sotif.evaluation.video import FrameLabel, WarningCounts, frame_warned, read_labels

PERSON = 6


def test_csv_and_jsonl_read_to_the_same_labels(tmp_path: Path):
    csv = tmp_path / "l.csv"
    csv.write_text("frame,should_warn,x1,y1,x2,y2\n0,1,10,20,30,60\n\n3,false,0,0,5,5\n")
    jsonl = tmp_path / "l.jsonl"
    jsonl.write_text('{"frame": 0, "should_warn": true, "box": [10, 20, 30, 60]}\n\n'
                     '{"frame": 3, "should_warn": false, "box": [0, 0, 5, 5]}\n')
    strip = [dataclasses.replace(label, line=0) for label in read_labels(csv)]
    assert strip == [dataclasses.replace(label, line=0) for label in read_labels(jsonl)]
    assert strip == [FrameLabel(0, True, (10.0, 20.0, 30.0, 60.0)), FrameLabel(3, False, (0.0, 0.0, 5.0, 5.0))]
    boxless = tmp_path / "b.csv"
    boxless.write_text("frame,should_warn\n2,0\n")
    assert read_labels(boxless) == [FrameLabel(2, False, None, 2)]


@pytest.mark.parametrize("name, text, line", [
    ("a.csv", "frame,should_warn\n0,1\n1,maybe\n", 3),
    ("a.csv", "frame,should_warn\n-1,1\n", 2),
    ("a.csv", "frame,should_warn\nx,1\n", 2),
    ("a.csv", "frame,should_warn\n0,1,4\n", 2),
    ("a.csv", "frame,warn\n0,1\n", 1),
    ("a.csv", "frame,should_warn\n0,1\n0,0\n", 3),
    ("a.csv", "frame,should_warn,x1,y1,x2,y2\n0,1,30,0,10,5\n", 2),
    ("a.csv", "frame,should_warn,x1,y1,x2,y2\n0,1,0,0,nan,5\n", 2),
    ("a.jsonl", '{"frame": 0, "should_warn": true}\n{"frame": 1\n', 2),
    ("a.jsonl", '{"frame": 0}\n', 1),
    ("a.jsonl", '{"frame": 1.5, "should_warn": true}\n', 1),
    ("a.jsonl", '{"frame": 0, "should_warn": true, "box": [1, 2, 3]}\n', 1),
])
def test_a_bad_label_names_its_file_and_line(tmp_path: Path, name, text, line):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(InputError) as err:
        read_labels(path)
    assert str(err.value).startswith(f"{path}:{line}: ")


@pytest.mark.parametrize("name, text", [("a.txt", "0,1\n"), ("a.csv", ""), ("a.csv", "frame,should_warn\n")])
def test_a_label_file_without_labels_is_refused(tmp_path: Path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(InputError, match=str(path)):
        read_labels(path)


def test_warning_counts():
    counts = WarningCounts()
    for should, warned in [(True, True), (True, True), (True, False), (False, True), (False, False),
                           (False, False), (False, False)]:
        counts.add(should, warned)
    record = counts.record()
    assert (record["true_positive"], record["false_negative"], record["false_positive"],
            record["true_negative"]) == (2, 1, 1, 3)
    assert record["accuracy"] == round(5 / 7, 4) and record["recall"] == round(2 / 3, 4)
    assert WarningCounts().record()["accuracy"] is None


def test_a_frame_warns_about_the_labelled_box_only_through_its_own_object():
    objects = ensemble_objects([([0, 0, 10, 20], PERSON, 0.9, 0.2), ([50, 0, 60, 20], PERSON, 0.4, 1.7)])
    objects = dataclasses.replace(objects, level=np.array([0, 2]))
    assert not frame_warned(objects, [0, 0, 10, 20])
    assert frame_warned(objects, [50, 0, 60, 20])
    assert frame_warned(objects, [50, 0, 60, 20], warned_level=2)
    assert not frame_warned(objects, [100, 0, 110, 20])      # missed: not a warning
    assert frame_warned(objects, None)                        # no box: any object warns
    assert not frame_warned(dataclasses.replace(objects, level=np.array([0, 0])), None)


@pytest.fixture(scope="module")
def worker_frames(tmp_path_factory) -> tuple[Path, list]:
    """Four synthetic frames of the sanitation worker (back, back, squatting, squatting) and their boxes."""
    import cv2

    from sotif.synth.camera import Camera
    from sotif.synth.render import render_frame
    from sotif.synth.world import Actor, EgoPose

    root = tmp_path_factory.mktemp("worker")
    boxes = []
    for k, posture in enumerate(("back", "back", "squatting", "squatting")):
        worker = Actor("person", 18.0 - k, -2.9, posture=posture, look="sanitation")
        image, labels = render_frame(Camera().scaled(320, 192), EgoPose(), [worker], seed=k)
        cv2.imwrite(str(root / f"{k:03d}.png"), image)
        boxes.append(labels[0].box)
    return root, boxes


def test_evaluate_video_scores_every_labelled_frame(tmp_path: Path, worker_frames, capsys):
    root, boxes = worker_frames
    labels = tmp_path / "labels.jsonl"
    labels.write_text("".join(json.dumps({"frame": k, "should_warn": k >= 2, "box": list(b)}) + "\n"
                              for k, b in enumerate(boxes) if k != 1))
    out = tmp_path / "out"
    assert main(["evaluate", "video", "--source", str(root), "--labels", str(labels), "--out", str(out),
                 "--ensemble", "builtin"]) == 0
    result = json.loads((out / "warning_accuracy.json").read_text())
    rows = result["frames"]
    assert [r["frame"] for r in rows] == [0, 2, 3]
    counts = result["warning_accuracy"]
    assert counts["frames"] == 3
    right = sum(r["should_warn"] == r["warned"] for r in rows)
    assert counts["accuracy"] == round(right / 3, 4)
    assert f"warning_accuracy={counts['accuracy']:.4f} over 3 frames" in capsys.readouterr().out


def test_evaluate_video_refuses_a_frame_past_the_end(tmp_path: Path, worker_frames, capsys):
    root, _ = worker_frames
    labels = tmp_path / "labels.csv"
    labels.write_text("frame,should_warn\n0,0\n9,1\n")
    assert main(["evaluate", "video", "--source", str(root), "--labels", str(labels), "--out",
                 str(tmp_path / "out"), "--ensemble", "builtin"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{labels}:3:" in err and "past the end" in err

"""Fixtures of the evaluation tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from eval_builders import ensemble_objects, write_detections, write_yolo_frame


@pytest.fixture
def tiny_yolo(tmp_path: Path) -> Path:
    """Two frames in two categories; 100x50 px images; classes a, b, c."""
    root = tmp_path / "ds"
    (root).mkdir()
    (root / "classes.txt").write_text("a\nb\nc\n")
    write_yolo_frame(root, "Env/Rain/Natural/1", ["0 0.5 0.5 0.2 0.4 0", "2 0.1 0.2 0.2 0.2 1"])
    write_yolo_frame(root, "Env/Rain/Handcraft/1", None)
    return root


CAR, TRUCK, PERSON = 0, 2, 6
W, H = 200, 100


def _label(cls, box, key):
    x0, y0, x1, y1 = box
    return f"{cls} {(x0 + x1) / 2 / W:.6f} {(y0 + y1) / 2 / H:.6f} {(x1 - x0) / W:.6f} {(y1 - y0) / H:.6f} {key}"


def _strip(x):
    return [x, 0, x + 10, 10]


@pytest.fixture
def hand_dataset(tmp_path: Path) -> tuple[Path, Path]:
    """Two frames whose every count is worked out in test_pesotif.py; returns (dataset, detections).

    Rain/Natural/1 is the frame of test_protocol.py (g0..g5, objects o0..o5); Snow/Handcraft/1 has
    one key person found with E* 1.5 and one ghost with E* 0.3.
    """
    root = tmp_path / "hand"
    gt1 = [(CAR, _strip(0), 0), (CAR, _strip(20), 1), (PERSON, _strip(40), 0), (PERSON, _strip(60), 1),
           (CAR, _strip(80), 0), (TRUCK, _strip(100), 0)]
    write_yolo_frame(root, "Env/Rain/Natural/1", [_label(c, b, k) for c, b, k in gt1], W, H)
    write_yolo_frame(root, "Env/Snow/Handcraft/1", [_label(PERSON, [10, 10, 30, 30], 1)], W, H)
    frame1 = ensemble_objects([
        (_strip(0), CAR, 0.9, 0.5), (_strip(20), CAR, 0.8, 2.0), (_strip(40), CAR, 0.7, 1.3),
        ([150, 50, 160, 60], PERSON, 0.6, 0.1), (_strip(0), CAR, 0.5, 1.7), (_strip(100), TRUCK, 0.4, 1.4),
    ])
    frame2 = ensemble_objects([([10, 10, 30, 30], PERSON, 0.9, 1.5), ([100, 60, 120, 80], CAR, 0.3, 0.3)])
    # Sources as another machine wrote them: only the trailing path matches the dataset.
    detections = write_detections(tmp_path / "detections.jsonl", [
        ("/elsewhere/hand/images/Env/Snow/Handcraft/1.png", W, H, frame2),
        ("/elsewhere/hand/images/Env/Rain/Natural/1.png", W, H, frame1),
    ])
    return root, detections

"""Fixtures of the evaluation tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from eval_builders import write_yolo_frame


@pytest.fixture
def tiny_yolo(tmp_path: Path) -> Path:
    """Two frames in two categories; 100x50 px images; classes a, b, c."""
    root = tmp_path / "ds"
    (root).mkdir()
    (root / "classes.txt").write_text("a\nb\nc\n")
    write_yolo_frame(root, "Env/Rain/Natural/1", ["0 0.5 0.5 0.2 0.4 0", "2 0.1 0.2 0.2 0.2 1"])
    write_yolo_frame(root, "Env/Rain/Handcraft/1", None)
    return root

"""Generated YOLO-format datasets and a tiny ultralytics model config for the tests."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

# Availability without importing: importing ultralytics (also done by the yolov5 tree) patches PIL
# process-wide, which must not happen while the other test modules are only being collected.
requires_ultralytics = pytest.mark.skipif(importlib.util.find_spec("ultralytics") is None,
                                          reason="needs the ultralytics extra (sotif[ultralytics])")
requires_yolov5 = pytest.mark.skipif(importlib.util.find_spec("yolov5") is None,
                                     reason="needs the original YOLOv5 tree (sotif[yolov5])")

# Two scales (strides 4 and 8), ~100k parameters: one epoch on a handful of 64 px images takes a second.
TINY_MODEL = """\
nc: 2
scales:
  n: [0.33, 0.25, 1024]
backbone:
  - [-1, 1, Conv, [16, 3, 2]]
  - [-1, 1, Conv, [32, 3, 2]]
  - [-1, 1, C2f, [32, True]]
  - [-1, 1, Conv, [64, 3, 2]]
  - [-1, 1, C2f, [64, True]]
head:
  - [[2, 4], 1, Detect, [nc]]
"""
NAMES = ("red", "green")
SIZE = 64


def write_dataset(root: Path, images: int = 6, seed: int = 0) -> Path:
    """Coloured rectangles on grey (red = class 0, green = class 1) in images/labels train and val."""
    rng = np.random.default_rng(seed)
    for split in ("train", "val"):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(images if split == "train" else 2):
            img = np.full((SIZE, SIZE, 3), 60, np.uint8)
            lines = []
            for cls, colour in enumerate(((0, 0, 255), (0, 255, 0))):
                w, h = rng.integers(14, 26, 2)
                x, y = rng.integers(2, SIZE - 28, 2)
                img[y:y + h, x:x + w] = colour
                lines.append(f"{cls} {(x + w / 2) / SIZE:.6f} {(y + h / 2) / SIZE:.6f} {w / SIZE:.6f} {h / SIZE:.6f}")
            cv2.imwrite(str(root / "images" / split / f"{i}.png"), img)
            (root / "labels" / split / f"{i}.txt").write_text("\n".join(lines) + "\n")
    yaml = root / "data.yaml"
    yaml.write_text("train: images/train\nval: images/val\nnames:\n" +
                    "".join(f"  {i}: {n}\n" for i, n in enumerate(NAMES)))
    return yaml


def write_model(path: Path) -> Path:
    path.write_text(TINY_MODEL)
    return path

"""Builders for small on-disk datasets (images + PeSOTIF-style labels) used by the evaluation tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image


def write_image(path: Path, width: int = 100, height: int = 50) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((height, width, 3), 90, dtype=np.uint8)).save(path)
    return path


def write_yolo_frame(root: Path, name: str, lines: list[str] | None, width: int = 100,
                     height: int = 50) -> Path:
    """``images/<name>.png`` and, unless ``lines`` is None, ``labels/<name>.txt``."""
    image = write_image(root / "images" / f"{name}.png", width, height)
    if lines is not None:
        label = root / "labels" / f"{name}.txt"
        label.parent.mkdir(parents=True, exist_ok=True)
        label.write_text("".join(line + "\n" for line in lines))
    return image


def write_coco(path: Path, images: list[dict], annotations: list[dict] | None,
               categories: list[dict]) -> Path:
    data = {"images": images, "categories": categories}
    if annotations is not None:
        data["annotations"] = annotations
    path.write_text(json.dumps(data))
    return path

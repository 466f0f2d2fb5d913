"""Ground truth of a rendered frame and its two on-disk forms: PeSOTIF YOLO lines and COCO json.

A YOLO line is ``class cx cy w h key`` normalised to [0, 1] (PeSOTIF's sixth column: key = 1 marks
a hard, safety-critical object). The COCO json carries the same objects in pixels with the key
flag, plus what the renderer knows and a human annotator would not (range, posture, visibility),
so analyses can slice by them. Both are read back by :mod:`sotif.data.datasets`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sotif.quantify.types import PESOTIF_CLASSES


@dataclass(frozen=True)
class ObjectLabel:
    """One labelled object: PeSOTIF class index, xyxy box in pixels and the key flag.

    ``distance`` is the range (m) of the object's nearest ground contact and ``lateral`` the
    lateral offset of its centre, both in the ego vehicle's frame; ``visible`` the fraction of it
    that is neither occluded nor outside the image; ``degradation`` what the frame's triggers do to
    an object at this range (see :func:`sotif.synth.triggers.degradation`).
    """

    cls: int
    box: tuple[float, float, float, float]
    key: bool
    ident: int = -1
    distance: float = float("nan")
    lateral: float = float("nan")
    posture: str | None = None
    look: str | None = None
    visible: float = 1.0
    degradation: float = 0.0

    @property
    def name(self) -> str:
        return PESOTIF_CLASSES[self.cls]


def yolo_lines(labels: Sequence[ObjectLabel], width: int, height: int) -> list[str]:
    """PeSOTIF label lines (``class cx cy w h key``, normalised, six decimals)."""
    lines = []
    for lab in labels:
        x0, y0, x1, y1 = lab.box
        cx, cy = (x0 + x1) / 2 / width, (y0 + y1) / 2 / height
        w, h = (x1 - x0) / width, (y1 - y0) / height
        lines.append(f"{lab.cls} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f} {int(lab.key)}")
    return lines


def write_yolo(path: str | Path, labels: Sequence[ObjectLabel], width: int, height: int) -> None:
    lines = yolo_lines(labels, width, height)
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def write_classes(path: str | Path, names: Sequence[str] = PESOTIF_CLASSES) -> None:
    Path(path).write_text("".join(f"{n}\n" for n in names), encoding="utf-8")


class CocoWriter:
    """Collects frames and writes one COCO json (atomically, so a reader never sees half a file).

    Category ids are class index + 1 (COCO reserves 0); ``categories`` lists all 11 PeSOTIF classes
    in index order, which is the order the evaluation reader maps back to indices.
    """

    def __init__(self, path: str | Path, info: dict[str, Any] | None = None,
                 class_names: Sequence[str] = PESOTIF_CLASSES):
        self.path = Path(path)
        self.info = dict(info or {})
        self.categories = [{"id": i + 1, "name": n} for i, n in enumerate(class_names)]
        self.images: list[dict[str, Any]] = []
        self.annotations: list[dict[str, Any]] = []

    def add(self, file_name: str, width: int, height: int, labels: Sequence[ObjectLabel],
            **image_fields: Any) -> None:
        image_id = len(self.images) + 1
        self.images.append({"id": image_id, "file_name": file_name, "width": width, "height": height,
                            **image_fields})
        for lab in labels:
            x0, y0, x1, y1 = lab.box
            extra = {k: v for k, v in asdict(lab).items() if k not in ("cls", "box", "key") and v is not None}
            self.annotations.append({
                "id": len(self.annotations) + 1, "image_id": image_id, "category_id": lab.cls + 1,
                "bbox": [round(x0, 3), round(y0, 3), round(x1 - x0, 3), round(y1 - y0, 3)],
                "area": round((x1 - x0) * (y1 - y0), 3), "iscrowd": 0, "key": int(lab.key), **extra,
            })

    def to_json(self) -> dict[str, Any]:
        return {"info": self.info, "images": self.images, "annotations": self.annotations,
                "categories": self.categories}

    def save(self) -> Path:
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), separators=(",", ":")), encoding="utf-8")
        tmp.replace(self.path)
        return self.path

"""Ground truth for evaluation: PeSOTIF-style YOLO folders and COCO json.

A PeSOTIF folder (and the synthetic world's output, which mirrors it) holds ``images/`` and
``labels/`` trees with the same relative paths; the folders between the root and an image are the
scenario taxonomy (``Environment/Rain/Natural/3.jpg``). A label line is
``class cx cy w h key`` normalised to [0, 1]; ``key = 1`` marks a safety-critical ("hard") object.
``classes.txt`` at the root lists the class names in index order (PeSOTIF's 11 when absent).

A COCO json names its images in ``images`` (``file_name`` relative to the json, width, height)
and its objects in ``annotations`` (``bbox`` xywh px, ``category_id`` and an ``uncertain`` or
``key`` flag per object); the folders in ``file_name`` are the taxonomy.

Readers are strict by default: the first bad label line, unreadable image or malformed annotation
raises :class:`InputError` naming the file and line. With ``lenient=True`` the frame it belongs to
is skipped and recorded in :attr:`GroundTruth.problems` instead. A label file without an image is
always recorded there (it cannot be scored), and an image without a label file has no objects.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from sotif.data.files import read_json
from sotif.data.sources import IMAGE_SUFFIXES
from sotif.errors import InputError
from sotif.quantify.types import PESOTIF_CLASSES

LABEL_COLUMNS = 6  # class cx cy w h key


@dataclass(frozen=True)
class GroundTruthFrame:
    """The annotated objects of one image.

    ``boxes`` is ``(N, 4)`` xyxy in pixels, ``labels`` ``(N,)`` class indices into the dataset's
    class names, ``key`` ``(N,)`` bool (True = hard/safety-critical). ``name`` is the image path
    relative to the image root with ``/`` separators (used to pair saved detections with frames);
    ``category`` is its folder part (``"Environment/Rain/Natural"``, ``""`` at the root).
    """

    source: str
    width: int
    height: int
    boxes: np.ndarray
    labels: np.ndarray
    key: np.ndarray
    name: str
    category: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "boxes", np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4))
        object.__setattr__(self, "labels", np.asarray(self.labels, dtype=np.int64).reshape(-1))
        object.__setattr__(self, "key", np.asarray(self.key, dtype=bool).reshape(-1))
        if not (len(self.boxes) == len(self.labels) == len(self.key)):
            raise ValueError("boxes, labels and key flags must have one row per object")

    def __len__(self) -> int:
        return self.boxes.shape[0]

    @property
    def category_parts(self) -> tuple[str, ...]:
        return tuple(p for p in self.category.split("/") if p)


@dataclass(frozen=True)
class DatasetProblem:
    """Something a reader skipped or could not pair: the file, line (if any) and what was wrong."""

    source: str
    message: str
    line: int | None = None

    def __str__(self) -> str:
        where = f"{self.source}:{self.line}" if self.line is not None else self.source
        return f"{where}: {self.message}"

    def to_json(self) -> dict[str, Any]:
        return {"source": self.source, "line": self.line, "message": self.message}


@dataclass
class GroundTruth:
    """A labelled dataset: its frames, class names and what reading it skipped."""

    frames: list[GroundTruthFrame]
    class_names: tuple[str, ...]
    root: Path
    problems: list[DatasetProblem] = field(default_factory=list)
    skipped: int = 0  # frames lenient reading left out

    def __len__(self) -> int:
        return len(self.frames)


class _Problems:
    """Strict: raise on the first problem. Lenient: record it and let the caller skip the frame."""

    def __init__(self, lenient: bool):
        self.lenient = lenient
        self.items: list[DatasetProblem] = []

    def report(self, source: str | Path, message: str, line: int | None = None) -> None:
        if not self.lenient:
            raise InputError(message, source=str(source), line=line)
        self.items.append(DatasetProblem(str(source), message, line))

    def note(self, source: str | Path, message: str) -> None:
        """Recorded in both modes: it does not invalidate any frame."""
        self.items.append(DatasetProblem(str(source), message))


def read_dataset(path: str | Path, *, lenient: bool = False) -> GroundTruth:
    """A YOLO/PeSOTIF folder or a COCO ``.json`` file, by what ``path`` is."""
    path = Path(path)
    if path.is_dir():
        return read_yolo_dataset(path, lenient=lenient)
    if path.is_file() and path.suffix.lower() == ".json":
        return read_coco_dataset(path, lenient=lenient)
    if not path.exists():
        raise InputError("dataset not found", source=str(path))
    raise InputError("a dataset is a folder (images/ + labels/) or a COCO .json file", source=str(path))


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` from the image header; InputError if it is not a readable image."""
    try:
        with Image.open(path) as im:
            width, height = im.size
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise InputError(f"unreadable image ({exc.__class__.__name__})", source=str(path)) from None
    if width <= 0 or height <= 0:
        raise InputError("image has zero size", source=str(path))
    return int(width), int(height)


# ------------------------------------------------------------------------------------ YOLO
def read_class_names(path: str | Path) -> tuple[str, ...]:
    path = Path(path)
    try:
        names = tuple(line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip())
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read class names ({exc.__class__.__name__})", source=str(path)) from None
    if not names:
        raise InputError("class list is empty", source=str(path))
    return names


def _yolo_layout(root: Path) -> tuple[Path, Path | None, Path]:
    """(image root, label root or None for labels beside images, folder holding classes.txt)."""
    if (root / "images").is_dir():
        return root / "images", (root / "labels") if (root / "labels").is_dir() else None, root
    if root.name == "images" and (root.parent / "labels").is_dir():
        return root, root.parent / "labels", root.parent
    return root, None, root


def read_yolo_dataset(root: str | Path, *, class_names: Iterable[str] | None = None,
                      lenient: bool = False) -> GroundTruth:
    """A PeSOTIF-style folder: ``images/<taxonomy>/N.jpg`` with ``labels/<taxonomy>/N.txt``."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset folder not found", source=str(root))
    image_root, label_root, meta_root = _yolo_layout(root)
    if class_names is not None:
        names = tuple(class_names)
    elif (meta_root / "classes.txt").is_file():
        names = read_class_names(meta_root / "classes.txt")
    else:
        names = PESOTIF_CLASSES
    problems = _Problems(lenient)
    images = sorted(p for p in image_root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not images:
        raise InputError("no images found", source=str(image_root))
    frames: list[GroundTruthFrame] = []
    for image in images:
        rel = image.relative_to(image_root)
        label = (label_root / rel).with_suffix(".txt") if label_root is not None else image.with_suffix(".txt")
        frame = _read_yolo_frame(image, label, rel, len(names), problems)
        if frame is not None:
            frames.append(frame)
    skipped = len(images) - len(frames)
    labels_dir = label_root if label_root is not None else image_root
    stems = {image.relative_to(image_root).with_suffix("") for image in images}
    for label in sorted(labels_dir.rglob("*.txt")):
        rel = label.relative_to(labels_dir).with_suffix("")
        if label.name != "classes.txt" and rel not in stems:
            problems.note(label, "label file has no image; not scored")
    return GroundTruth(frames, names, root, problems.items, skipped)


def _read_yolo_frame(image: Path, label: Path, rel: Path, num_classes: int,
                     problems: _Problems) -> GroundTruthFrame | None:
    try:
        width, height = image_size(image)
    except InputError as exc:
        problems.report(image, str(exc).removeprefix(f"{image}: "))
        return None
    rows: list[tuple[int, float, float, float, float, int]] = []
    if label.is_file():
        try:
            text = label.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            problems.report(label, f"unreadable label file ({exc.__class__.__name__})")
            return None
        for number, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            row = _parse_label_line(line, num_classes)
            if isinstance(row, str):
                problems.report(label, row, number)
                return None
            rows.append(row)
    data = np.array(rows, dtype=np.float64).reshape(-1, LABEL_COLUMNS)
    cx, cy, w, h = data[:, 1] * width, data[:, 2] * height, data[:, 3] * width, data[:, 4] * height
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    # A centre/size inside [0, 1] can still put a corner a hair outside the image.
    boxes = np.clip(boxes, 0.0, [width, height, width, height])
    name = PurePosixPath(*rel.parts).as_posix()
    return GroundTruthFrame(str(image), width, height, boxes, data[:, 0].astype(np.int64),
                            data[:, 5].astype(bool), name, PurePosixPath(*rel.parts[:-1]).as_posix()
                            if len(rel.parts) > 1 else "")


def _parse_label_line(line: str, num_classes: int) -> tuple[int, float, float, float, float, int] | str:
    """The parsed row, or the reason the line is bad."""
    cols = line.split()
    if len(cols) != LABEL_COLUMNS:
        return f"expected {LABEL_COLUMNS} columns (class cx cy w h key), got {len(cols)}"
    try:
        values = [float(c) for c in cols]
    except ValueError:
        return f"non-numeric value in {line.strip()!r}"
    cls, cx, cy, w, h, key = values
    if not np.isfinite(values).all():
        return "NaN or inf in label"
    if cls != int(cls) or not 0 <= cls < num_classes:
        return f"class index {cols[0]} outside 0..{num_classes - 1}"
    if not all(0.0 <= v <= 1.0 for v in (cx, cy, w, h)):
        return f"coordinates must be normalised to [0, 1], got {' '.join(cols[1:5])}"
    if w <= 0.0 or h <= 0.0:
        return "box has zero width or height"
    if key not in (0.0, 1.0):
        return f"key flag must be 0 or 1, got {cols[5]}"
    return int(cls), cx, cy, w, h, int(key)


# ------------------------------------------------------------------------------------ COCO
def read_coco_dataset(path: str | Path, *, image_root: str | Path | None = None,
                      lenient: bool = False) -> GroundTruth:
    """A COCO json whose annotations carry an ``uncertain`` (or ``key``) flag.

    Class indices follow the order of ``categories``; ``file_name`` resolves against
    ``image_root`` (default: the json's folder).
    """
    path = Path(path)
    data = read_json(path, "COCO json")
    if not isinstance(data, dict):
        raise InputError("a COCO json is an object with images, annotations and categories", source=str(path))
    # Without these the file says nothing to score, so even lenient reading stops here.
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise InputError(f"COCO json has no {key!r} list", source=str(path))
    base = Path(image_root) if image_root is not None else path.parent
    problems = _Problems(lenient)

    category_index: dict[Any, int] = {}
    names: list[str] = []
    for i, cat in enumerate(data["categories"]):
        if not isinstance(cat, dict) or "id" not in cat or "name" not in cat:
            raise InputError(f"categories[{i}] needs 'id' and 'name'", source=str(path))
        if not _coco_id(cat["id"]):
            raise InputError(f"categories[{i}].id must be an integer or a string, got {cat['id']!r}",
                             source=str(path))
        category_index[cat["id"]] = len(names)
        names.append(str(cat["name"]))

    images: dict[Any, dict[str, Any]] = {}
    bad_images: set[Any] = set()
    for i, im in enumerate(data["images"]):
        if not isinstance(im, dict) or not {"id", "file_name"} <= im.keys():
            problems.report(path, f"images[{i}] needs 'id' and 'file_name'")
            continue
        if not _coco_id(im["id"]) or not isinstance(im["file_name"], str):
            problems.report(path, f"images[{i}]: id must be an integer or a string and file_name a path, "
                                  f"got {im['id']!r} and {im['file_name']!r}")
            continue
        images[im["id"]] = {"entry": im, "rows": []}

    for ann in data["annotations"]:
        row = _parse_coco_annotation(ann, category_index)
        image_id = ann.get("image_id") if isinstance(ann, dict) else None
        if not _coco_id(image_id):
            problems.report(path, f"annotation image_id must be an integer or a string, got {image_id!r}")
            continue
        if isinstance(row, str) or image_id not in images:
            problems.report(path, row if isinstance(row, str) else f"image_id {image_id!r} is not in images")
            bad_images.add(image_id)
            continue
        images[image_id]["rows"].append(row)

    frames: list[GroundTruthFrame] = []
    for image_id, item in images.items():
        if image_id in bad_images:
            continue
        im = item["entry"]
        file = base / im["file_name"]
        try:
            width, height = image_size(file)
        except InputError as exc:
            problems.report(file, str(exc).removeprefix(f"{file}: "))
            continue
        rows = np.array(item["rows"], dtype=np.float64).reshape(-1, 6)
        boxes = rows[:, :4].copy()
        boxes[:, 2:] += boxes[:, :2]
        rel = PurePosixPath(str(im["file_name"]).replace("\\", "/"))
        frames.append(GroundTruthFrame(str(file), width, height, np.clip(boxes, 0.0, [width, height] * 2),
                                       rows[:, 4].astype(np.int64), rows[:, 5].astype(bool),
                                       rel.as_posix(), rel.parent.as_posix() if rel.parent.parts else ""))
    frames.sort(key=lambda f: f.name)
    return GroundTruth(frames, tuple(names), path, problems.items, len(data["images"]) - len(frames))


def _coco_id(value: Any) -> bool:
    """COCO ids are integers (or, in some exports, strings); a list or an object is no id."""
    return isinstance(value, (int, str)) and not isinstance(value, bool)


def _parse_coco_annotation(ann: Any, category_index: dict[Any, int]) -> tuple[float, ...] | str:
    if not isinstance(ann, dict):
        return "annotation is not an object"
    where = f"annotation id {ann.get('id', '?')}"
    bbox = ann.get("bbox")
    if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(v, (int, float)) for v in bbox)):
        return f"{where}: bbox must be [x, y, w, h]"
    x, y, w, h = (float(v) for v in bbox)
    if not np.isfinite([x, y, w, h]).all() or w <= 0 or h <= 0 or x < 0 or y < 0:
        return f"{where}: bbox {bbox} is not a positive box inside the image"
    if not _coco_id(ann.get("category_id")) or ann.get("category_id") not in category_index:
        return f"{where}: category_id {ann.get('category_id')!r} is not in categories"
    flag = ann.get("uncertain", ann.get("key"))
    if flag not in (0, 1, True, False):
        return f"{where}: needs an 'uncertain' (or 'key') flag of 0 or 1"
    return x, y, w, h, float(category_index[ann["category_id"]]), float(bool(flag))

"""A YOLO-format training set: its dataset ``.yaml``, checked strictly, and staged for a trainer.

The ``.yaml`` is the one ultralytics and YOLOv5 read::

    path: ../datasets/coco128   # optional; relative to this file (ultralytics: to its datasets dir)
    train: images/train          # a folder, a .txt list of images, an image, or a list of those
    val: images/train            # optional, defaults to train
    names: {0: person, 1: bicycle, ...}   # or a list; nc, if given, must agree

Each image's labels are at the image's path with the last ``/images/`` replaced by ``/labels/`` and
the suffix by ``.txt``; a missing or empty label file is a background image. A label line is
``class cx cy w h`` normalised to [0, 1] (a sixth column, PeSOTIF's key flag, is accepted and not
used). Every problem is an :class:`InputError` naming the file and line, before any training starts:
both frameworks would otherwise drop a bad image or label file with a warning and train on less.

:func:`stage` writes a view of the checked set into the run folder (symlinked images, rewritten
five-column labels, an absolute-path ``data.yaml``), so the frameworks' label caches land there and
never beside the user's data.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml

from sotif.data.datasets import image_size
from sotif.data.files import read_text
from sotif.data.sources import IMAGE_SUFFIXES
from sotif.errors import InputError

SPLITS = ("train", "val")


@dataclass(frozen=True)
class Sample:
    image: Path
    width: int
    height: int
    labels: tuple[tuple[int, float, float, float, float], ...]  # (class, cx, cy, w, h) normalised


@dataclass
class TrainingData:
    source: Path                     # the dataset .yaml
    names: list[str]
    splits: dict[str, list[Sample]]  # "train", "val"

    @property
    def num_classes(self) -> int:
        return len(self.names)

    def summary(self) -> dict:
        return {"data": str(self.source), "classes": self.num_classes,
                **{f"{s}_images": len(v) for s, v in self.splits.items()},
                **{f"{s}_objects": sum(len(x.labels) for x in v) for s, v in self.splits.items()}}


def _yaml_lines(text: str) -> dict[str, int]:
    """1-based line of each top-level key's value, for messages that point into the file."""
    try:
        node = yaml.compose(text)
    except yaml.YAMLError:
        return {}
    if not isinstance(node, yaml.MappingNode):
        return {}
    return {k.value: v.start_mark.line + 1 for k, v in node.value if isinstance(k, yaml.ScalarNode)}


def _names(value, where: dict, source: str) -> list[str]:
    line = where.get("names")
    if isinstance(value, list) and value:
        return [str(v) for v in value]
    if isinstance(value, dict) and value:
        try:
            index = sorted(int(k) for k in value)
        except (TypeError, ValueError):
            raise InputError("names keys must be class indices 0, 1, ...", source=source, line=line) from None
        if index != list(range(len(index))):
            raise InputError("names must number the classes 0, 1, ... without gaps", source=source, line=line)
        return [str(value[k] if k in value else value[str(k)]) for k in index]
    raise InputError("names must be a non-empty list or {index: name} mapping", source=source, line=line)


def label_path(image: Path) -> Path:
    """YOLO's convention, as both frameworks apply it: the last ``/images/`` becomes ``/labels/``."""
    text = str(image)
    images, labels = f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}"
    if images in text:
        text = labels.join(text.rsplit(images, 1))
    return Path(text).with_suffix(".txt")


def read_labels(path: Path, num_classes: int) -> tuple[tuple[int, float, float, float, float], ...]:
    """The boxes of one label file; a missing file is a background image."""
    if not path.is_file():
        return ()
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read label file ({exc.__class__.__name__})", source=str(path)) from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        cols = line.split()
        if not cols:
            continue
        if len(cols) not in (5, 6):
            raise InputError(f"expected 5 columns (class cx cy w h) or 6 (with the key flag), found {len(cols)}",
                             source=str(path), line=number)
        try:
            values = [float(c) for c in cols[:5]]
        except ValueError:
            raise InputError(f"non-numeric value in {line.strip()!r}", source=str(path), line=number) from None
        cls, box = values[0], values[1:]
        if not cls.is_integer() or not 0 <= cls < num_classes:
            raise InputError(f"class {cols[0]} is not an index below the {num_classes} classes",
                             source=str(path), line=number)
        if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in box) or box[2] <= 0 or box[3] <= 0:
            raise InputError("box must be cx cy w h normalised to [0, 1] with w, h > 0",
                             source=str(path), line=number)
        rows.append((int(cls), *box))
    return tuple(rows)


def _images(entry: str, root: Path, source: str, line: int | None) -> list[tuple[Path, str, int | None]]:
    """``(image, file that named it, line)`` for one train/val entry."""
    path = Path(entry) if Path(entry).is_absolute() else root / entry
    if path.is_dir():
        found = sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        return [(p, source, line) for p in found]
    if path.is_file() and path.suffix.lower() == ".txt":
        out = []
        for number, text in enumerate(read_text(path, "image list").splitlines(), start=1):
            if text.strip():
                image = Path(text.strip())
                out.append((image if image.is_absolute() else path.parent / image, str(path), number))
        return out
    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        return [(path, source, line)]
    raise InputError(f"{path} does not exist (expected a folder, a .txt list of images or an image)",
                     source=source, line=line)


def read_training_data(path: str | Path) -> TrainingData:
    """Read and check a dataset ``.yaml`` and every image and label file it names."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InputError("dataset yaml not found", source=source)
    text = read_text(path, "dataset yaml")
    try:
        spec = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"not valid YAML ({getattr(exc, 'problem', exc)})", source=source,
                         line=mark.line + 1 if mark is not None else None) from None
    if not isinstance(spec, dict):
        raise InputError("a dataset yaml is a mapping with train, val and names", source=source)
    where = _yaml_lines(text)
    root = path.parent
    if spec.get("path"):
        root = Path(str(spec["path"])) if Path(str(spec["path"])).is_absolute() else path.parent / str(spec["path"])
        if not root.is_dir():
            raise InputError(f"path {root} is not a folder", source=source, line=where.get("path"))
    names = _names(spec.get("names"), where, source)
    if "nc" in spec and spec["nc"] != len(names):
        raise InputError(f"nc is {spec['nc']} but names lists {len(names)} classes", source=source,
                         line=where.get("nc"))
    if not spec.get("train"):
        raise InputError("no train entry", source=source)
    splits: dict[str, list[Sample]] = {}
    for split in SPLITS:
        key = split if spec.get(split) else "train"
        entries = spec[key] if isinstance(spec[key], list) else [spec[key]]
        samples = []
        for entry in entries:
            for image, named_in, line in _images(str(entry), root, source, where.get(key)):
                if not image.is_file():
                    raise InputError(f"image {image} does not exist", source=named_in, line=line)
                try:
                    width, height = image_size(image)
                except InputError as exc:
                    raise InputError(str(exc), source=named_in, line=line) from None
                samples.append(Sample(image.resolve(), width, height, read_labels(label_path(image), len(names))))
        if not samples:
            raise InputError(f"{key} names no images", source=source, line=where.get(key))
        splits[split] = samples
    return TrainingData(path.resolve(), names, splits)


def _link(src: Path, dst: Path) -> None:
    try:
        os.symlink(src, dst)
    except OSError:  # no symlinks (e.g. Windows without developer mode): copy instead
        shutil.copyfile(src, dst)


def stage(data: TrainingData, folder: Path) -> Path:
    """Write the checked set under ``folder`` for the frameworks' loaders; returns its ``data.yaml``."""
    if folder.exists():
        shutil.rmtree(folder)  # a resumed run re-stages: the source may have been fixed meanwhile
    for split, samples in data.splits.items():
        images, labels = folder / "images" / split, folder / "labels" / split
        images.mkdir(parents=True)
        labels.mkdir(parents=True)
        for i, sample in enumerate(samples):
            name = f"{i:06d}_{sample.image.name}"  # flat and unique whatever the source layout
            _link(sample.image, images / name)
            (labels / name).with_suffix(".txt").write_text(
                "".join(f"{c} {x:.6f} {y:.6f} {w:.6f} {h:.6f}\n" for c, x, y, w, h in sample.labels))
    spec = {"path": str(folder.resolve()), "train": "images/train", "val": "images/val",
            "names": dict(enumerate(data.names))}
    out = folder / "data.yaml"
    out.write_text(yaml.safe_dump(spec, sort_keys=False))
    return out

"""``detections.jsonl``: one JSON line per frame, written as frames complete and read back.

A frame line holds ``source`` (path or video), ``frame`` (index), ``width``/``height``,
``members`` (T), ``class_names``, ``score`` (the risk score the levels follow) and ``objects``
(every field of :meth:`EnsembleObjects.records`, ``scores`` with every risk score among them).
A frame that could not be processed is a line with ``error`` instead of ``objects``. Lines written
before scores were saved (no ``score``, no ``scores``) still read: their levels followed E*.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from sotif.data.jsonfile import parse_json
from sotif.errors import InputError
from sotif.quantify.scores import DEFAULT_SCORE, SCORES
from sotif.quantify.types import EnsembleObjects


@dataclass
class FrameDetections:
    source: str
    frame: int
    width: int
    height: int
    objects: EnsembleObjects
    extra: dict[str, Any]


def frame_record(source: str, frame: int, width: int, height: int, objects: EnsembleObjects,
                 **extra: Any) -> dict[str, Any]:
    return {
        "source": source, "frame": frame, "width": width, "height": height,
        "members": objects.members, "class_names": list(objects.class_names), "score": objects.score,
        "objects": objects.records(), **extra,
    }


def error_record(source: str, frame: int, error: str) -> dict[str, Any]:
    return {"source": source, "frame": frame, "error": error}


class JsonlWriter:
    """Appends one line per frame and flushes it, so a killed run keeps every finished frame."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file: IO[str] = open(self.path, "w", encoding="utf-8")

    def write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def optional_writer(path: str | Path | None) -> AbstractContextManager[JsonlWriter | None]:
    """A :class:`JsonlWriter` for ``path``, or nothing to write to when ``path`` is None."""
    return JsonlWriter(path) if path is not None else contextlib.nullcontext()


def read_detections(path: str | Path, *, skip_errors: bool = True) -> Iterator[FrameDetections]:
    """Frames of a ``detections.jsonl``; malformed lines raise naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise InputError("detections file not found", source=str(path))
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            rec = parse_json(line, str(path), "line", line=number)
            if not isinstance(rec, dict) or "source" not in rec:
                raise InputError("a frame line needs a 'source' field", source=str(path), line=number)
            if "error" in rec:
                if skip_errors:
                    continue
                raise InputError(f"frame failed: {rec['error']}", source=str(path), line=number)
            score = rec.get("score", DEFAULT_SCORE)
            if score not in SCORES:
                raise InputError(f"unknown risk score {score!r}", source=str(path), line=number)
            try:
                objects = EnsembleObjects.from_records(
                    rec["objects"], int(rec["members"]), rec.get("class_names", ()),
                    num_classes=len(rec.get("class_names", ())) or None,
                    source=f"{path}:{number}", score=score)
                width, height = int(rec["width"]), int(rec["height"])
            except KeyError as exc:
                raise InputError(f"missing field {exc}", source=str(path), line=number) from None
            extra = {k: v for k, v in rec.items()
                     if k not in ("source", "frame", "width", "height", "members", "class_names", "score",
                                  "objects")}
            yield FrameDetections(rec["source"], int(rec.get("frame", 0)), width, height, objects, extra)


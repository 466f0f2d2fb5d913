"""``detections.jsonl``: one JSON line per frame, written as frames complete and read back.

A frame line holds ``source`` (path or video), ``frame`` (index), ``width``/``height``,
``members`` (T), ``class_names``, ``score`` (the risk score the levels follow) and ``objects``
(every field of :meth:`EnsembleObjects.records`, ``scores`` with every risk score among them).
A frame that could not be processed is a line with ``error`` instead of ``objects``. Lines written
before scores were saved (no ``score``, no ``scores``) still read: their levels followed E*.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from sotif.data.files import parse_json
from sotif.errors import InputError
from sotif.quantify.scores import DEFAULT_SCORE, SCORES
from sotif.quantify.types import LEVEL_NAMES, EnsembleObjects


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


def read_detections(path: str | Path, *, skip_errors: bool = True) -> Iterator[FrameDetections]:
    """Frames of a ``detections.jsonl``; malformed lines raise naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise InputError("detections file not found", source=str(path))
    with open(path, "rb") as f:
        for number, raw in enumerate(f, start=1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise InputError(f"not UTF-8 text (byte {exc.start})", source=str(path), line=number) from None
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
            members = rec.get("members")
            if isinstance(members, bool) or not isinstance(members, int) or members < 1:
                raise InputError(f"members must be an integer >= 1, got {members!r}", source=str(path), line=number)
            if not isinstance(rec.get("objects"), list):
                raise InputError(f"objects must be a list, got {rec.get('objects')!r}"[:200], source=str(path),
                                 line=number)
            for index, obj in enumerate(rec["objects"]):
                _check_object(obj, members, f"objects[{index}]", str(path), number)
            try:
                objects = EnsembleObjects.from_records(
                    rec["objects"], members, rec.get("class_names", ()),
                    num_classes=len(rec.get("class_names", ())) or None,
                    source=f"{path}:{number}", score=score)
                width, height = int(rec["width"]), int(rec["height"])
            except KeyError as exc:
                raise InputError(f"missing field {exc}", source=str(path), line=number) from None
            extra = {k: v for k, v in rec.items()
                     if k not in ("source", "frame", "width", "height", "members", "class_names", "score",
                                  "objects")}
            yield FrameDetections(rec["source"], int(rec.get("frame", 0)), width, height, objects, extra)



_INTEGER_FIELDS = ("detected", "level", "label", "members")
_NUMBER_FIELDS = ("confidence", "entropy", "penalized_entropy", "member_entropy")
_BOX_FIELDS = ("box", "box_std")


def _check_object(obj: Any, members: int, key: str, source: str, line: int) -> None:
    """One saved object: every number finite, levels and counts in range (a NaN or a level 7 would
    reach the scoring as a value no ensemble can produce)."""
    def bad(message: str) -> InputError:
        return InputError(f"{key}.{message}"[:300], source=source, line=line)

    if not isinstance(obj, dict):
        raise InputError(f"{key} must be an object, got {obj!r}"[:300], source=source, line=line)
    for name in _INTEGER_FIELDS:
        if name in obj and (isinstance(obj[name], bool) or not isinstance(obj[name], int)):
            raise bad(f"{name} must be an integer, got {obj[name]!r}")
    for name in _NUMBER_FIELDS:
        value = obj.get(name, 0.0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad(f"{name} must be a finite number, got {value!r}")
    for name in _BOX_FIELDS:
        value = obj.get(name, [0.0] * 4)
        if not (isinstance(value, list) and len(value) == 4 and all(_finite(v) for v in value)):
            raise bad(f"{name} must be 4 finite numbers, got {value!r}")
    probs = obj.get("probs", [])
    if not (isinstance(probs, list) and probs and all(_finite(v) and 0.0 <= v <= 1.0 for v in probs)):
        raise bad(f"probs must be a list of probabilities in [0, 1], got {probs!r}")
    if not 0 <= obj.get("level", 0) < len(LEVEL_NAMES):
        raise bad(f"level must be 0 (low), 1 (medium) or 2 (high), got {obj['level']}")
    if not 0 <= obj.get("detected", 0) <= members:
        raise bad(f"detected must lie in [0, {members}] (the line's members), got {obj['detected']}")
    if obj.get("members", members) != members:
        raise bad(f"members must be the line's {members}, got {obj['members']}")
    scores = obj.get("scores", {})
    if not isinstance(scores, dict) or not all(_finite(v) for v in scores.values()):
        raise bad(f"scores must be an object of finite numbers, got {scores!r}")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

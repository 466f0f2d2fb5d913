"""The run log: every step of the online loop as JSON messages in an MCAP file (Foxglove-viewable).

Messages are written unchunked and the file is flushed after every step, so a run killed with
SIGKILL loses at most the step it was writing; :func:`read_log` reads such a truncated file up to
its last complete message.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any, Iterator

from sotif.errors import InputError
from sotif.outputs import jsonable

_OBJ = {"type": "object"}
SCHEMAS: dict[str, dict[str, Any]] = {
    "/camera/image": {
        "title": "foxglove.CompressedImage", "type": "object",
        "properties": {"timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                                       "nsec": {"type": "integer"}}},
                       "frame_id": {"type": "string"}, "format": {"type": "string"},
                       "data": {"type": "string", "contentEncoding": "base64"}},
    },
    "/perception/members": {"title": "sotif.MemberDetections", "type": "object",
                            "properties": {"members": {"type": "array", "items": _OBJ},
                                           "faults": {"type": "array", "items": _OBJ}}},
    "/perception/objects": {"title": "sotif.EnsembleObjects", "type": "object",
                            "properties": {"objects": {"type": "array", "items": _OBJ},
                                           "class_names": {"type": "array", "items": {"type": "string"}}}},
    "/tracks": {"title": "sotif.Tracks", "type": "object",
                "properties": {"tracks": {"type": "array", "items": _OBJ}}},
    "/risk": {"title": "sotif.Risk", "type": "object",
              "properties": {"inherent": {"type": "number"}, "external": {"type": "number"},
                             "overall": {"type": "number"}, "terms": _OBJ}},
    "/state": {"title": "sotif.SupervisorState", "type": "object",
               "properties": {"state": {"type": "string"}, "target_speed": {"type": "number"},
                              "transition": {"type": ["object", "null"]}}},
    "/plan": {"title": "sotif.Plan", "type": "object",
              "properties": {"status": {"type": "string"}, "force": {"type": "number"},
                             "steer": {"type": "number"}, "solve_ms": {"type": "number"},
                             "trajectory": {"type": "array"}}},
    "/vehicle": {"title": "sotif.VehicleState", "type": "object",
                 "properties": {k: {"type": "number"} for k in ("t", "u", "v", "r", "phi", "X", "Y")}},
    "/timings": {"title": "sotif.StageTimings", "type": "object",
                 "properties": {"stages_ms": _OBJ, "over_budget": {"type": "array"}}},
    "/events": {"title": "sotif.Event", "type": "object",
                "properties": {"kind": {"type": "string"}, "message": {"type": "string"}}},
    "/truth": {"title": "sotif.GroundTruth", "type": "object",
               "properties": {"worker_x": {"type": "number"}, "worker_y": {"type": "number"},
                              "posture": {"type": "string"}, "worker_box": {"type": ["array", "null"]},
                              "worker_key": {"type": ["boolean", "null"]}}},
    "/run": {"title": "sotif.RunInfo", "type": "object"},
}
# First path segment of every topic the loop writes; anything before it is a run's prefix.
TOPIC_ROOTS = frozenset(topic.strip("/").split("/")[0] for topic in SCHEMAS)


def image_message(jpeg: bytes, t: float, frame_id: str = "camera") -> dict[str, Any]:
    sec = int(t)
    return {"timestamp": {"sec": sec, "nsec": int(round((t - sec) * 1e9))}, "frame_id": frame_id,
            "format": "jpeg", "data": base64.b64encode(jpeg).decode("ascii")}


class RunLog:
    """Append-only MCAP writer with one JSON-schema channel per topic."""

    def __init__(self, path: str | Path):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise InputError("log folder does not exist", source=str(self.path.parent))
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"cannot write the log ({exc.strerror})", source=str(self.path)) from None
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE,
                              use_statistics=True, use_summary_offsets=True)
        self._writer.start(profile="", library="sotif")
        self._channels: dict[str, int] = {}
        self._closed = False

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            schema = SCHEMAS.get(topic, _OBJ)
            schema_id = self._writer.register_schema(
                name=schema.get("title", topic.strip("/").replace("/", ".")), encoding="jsonschema",
                data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=schema_id)
        return self._channels[topic]

    def write(self, topic: str, t: float, message: dict[str, Any]) -> None:
        stamp = int(round(t * 1e9))
        self._writer.add_message(self._channel(topic), log_time=stamp, publish_time=stamp,
                                 data=json.dumps(message, separators=(",", ":"), default=jsonable).encode())

    def end_step(self) -> None:
        """Push the step to the OS: after this a SIGKILL cannot lose it."""
        self._file.flush()

    def close(self) -> None:
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_log(path: str | Path) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """(topic, time s, message) of every complete message, also of a log cut short by a kill."""
    from mcap.exceptions import InvalidMagic
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    path = Path(path)
    if not path.is_file():
        raise InputError("log not found", source=str(path))
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, skip_magic=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except InvalidMagic:
                raise InputError("not an MCAP file", source=str(path)) from None
            except Exception:  # noqa: BLE001 - a tail cut by a kill surfaces as one of several reader errors
                return
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message):
                yield channels[record.channel_id], record.log_time / 1e9, json.loads(record.data)


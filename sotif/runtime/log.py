"""The run log: every step of a run as JSON messages in an MCAP file (Foxglove-viewable).

The topics, their JSON schemas, the writer and the reader all come from the typed messages of
:mod:`sotif.scenario.record`: a run's topics are ``PREFIX + Message.TOPIC`` (the prefix names the
run, e.g. ``/puadm``); a run whose plant is reached over CAN also writes every frame of the vehicle
interface on ``PREFIX/can/frames`` (:class:`~sotif.scenario.record.CanFrame`). Messages are written
unchunked and the file is flushed after every step, so a run killed with SIGKILL loses at most the
step it was writing; :func:`read_log` reads such a truncated file up to its last complete message
and :func:`load_runs` drops the incomplete step.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from sotif.errors import InputError
from sotif.outputs import jsonable
from sotif.scenario.record import (
    INTERFACE_TYPES,
    MESSAGE_TYPES,
    STEP_MESSAGES,
    CanFrame,
    RunInfo,
    RunRecord,
    Step,
    from_json,
    json_schema,
    to_json,
)

SCHEMAS: dict[str, dict[str, Any]] = {tp.TOPIC: json_schema(tp) for tp in MESSAGE_TYPES}
# A run whose plant is reached over CAN also writes these.
INTERFACE_SCHEMAS: dict[str, dict[str, Any]] = {tp.TOPIC: json_schema(tp) for tp in INTERFACE_TYPES}
# First path segment of every topic a run writes; anything before it is a run's prefix.
TOPIC_ROOTS = frozenset(topic.strip("/").split("/")[0] for topic in SCHEMAS | INTERFACE_SCHEMAS)
_OBJECT = {"type": "object"}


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
            key = split_topic(topic)[1]
            schema = SCHEMAS.get(key) or INTERFACE_SCHEMAS.get(key, _OBJECT)
            schema_id = self._writer.register_schema(
                name=schema.get("title", topic.strip("/").replace("/", ".")), encoding="jsonschema",
                data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=schema_id)
        return self._channels[topic]

    def write(self, topic: str, t: float, message: dict[str, Any]) -> None:
        """One JSON message; a known topic (after the run prefix) gets its message type's schema."""
        stamp = int(round(t * 1e9))
        self._writer.add_message(self._channel(topic), log_time=stamp, publish_time=stamp,
                                 data=json.dumps(message, separators=(",", ":"), default=jsonable).encode())

    def write_info(self, prefix: str, info: RunInfo) -> None:
        self.write(prefix.rstrip("/") + RunInfo.TOPIC, 0.0, to_json(info))

    def write_step(self, prefix: str, step: Step) -> None:
        """Every message of ``step`` on the run's topics, then :meth:`end_step`."""
        prefix = prefix.rstrip("/")
        for name, (tp, many) in STEP_MESSAGES.items():
            value = getattr(step, name)
            for message in (value if many else [] if value is None else [value]):
                self.write(prefix + tp.TOPIC, step.t, to_json(message))
        self.end_step()

    def write_frames(self, prefix: str, t: float, frames: Sequence[CanFrame]) -> None:
        """The vehicle interface's frames of the step at ``t`` (before :meth:`write_step` flushes it)."""
        for frame in frames:
            self.write(prefix.rstrip("/") + CanFrame.TOPIC, t, to_json(frame))

    def end_step(self) -> None:
        """Push the step to the OS: after this a SIGKILL cannot lose it."""
        self._file.flush()

    def close(self) -> None:
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def split_topic(topic: str) -> tuple[str, str]:
    """(run name, topic within the run): ``/puadm/plan`` → ("puadm", "/plan"); no prefix → "run"."""
    parts = topic.strip("/").split("/")
    if parts[0] in TOPIC_ROOTS or len(parts) == 1:
        return "run", "/" + "/".join(parts)
    return parts[0], "/" + "/".join(parts[1:])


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


_STEP_TOPICS = {tp.TOPIC: (name, tp, many) for name, (tp, many) in STEP_MESSAGES.items()}


def load_runs(path: str | Path) -> dict[str, RunRecord]:
    """Every run in a log, by name (its topic prefix), with its complete steps in order."""
    infos: dict[str, RunInfo] = {}
    steps: dict[str, list[Step]] = {}
    frames: dict[str, list[CanFrame]] = {}
    open_steps: dict[str, dict[str, Any]] = {}   # per run, the fields of the step being read

    def close(run: str) -> None:
        parts = open_steps.pop(run, None)
        if parts is not None and all(k in parts for k in ("plan", "vehicle")):
            steps.setdefault(run, []).append(Step(**parts))

    for topic, t, msg in read_log(path):
        run, key = split_topic(topic)
        if key == RunInfo.TOPIC:
            infos[run] = from_json(RunInfo, msg, source=f"{path}: {topic}")
            continue
        if key == CanFrame.TOPIC:
            frames.setdefault(run, []).append(from_json(CanFrame, msg, source=f"{path}: {topic}"))
            continue
        if key not in _STEP_TOPICS:
            continue   # a topic of a later version: not ours to read
        name, tp, many = _STEP_TOPICS[key]
        if run in open_steps and open_steps[run]["t"] != t:
            close(run)
        parts = open_steps.setdefault(run, {"t": t})
        value = from_json(tp, msg, source=f"{path}: {topic}")
        if many:
            parts.setdefault(name, []).append(value)
        else:
            parts[name] = value
    # A killed run can end mid-step: a step whose plan and vehicle state were not written is dropped.
    for run in list(open_steps):
        close(run)
    missing = sorted(set(steps) - set(infos))
    if missing:
        raise InputError(f"run {missing[0]} has no {RunInfo.TOPIC} message", source=str(path))
    if not steps:
        raise InputError("the log holds no complete loop step", source=str(path))
    return {run: RunRecord(run, infos[run], steps.get(run, []), can_frames=frames.get(run, [])) for run in infos}

"""The run log: every step of a run as JSON messages in an MCAP file, and what Foxglove draws of it.

The topics, their JSON schemas, the writer and the reader all come from the typed messages of
:mod:`sotif.scenario.record`: a run's topics are ``PREFIX + Message.TOPIC`` (the prefix names the
run, e.g. ``/puadm``); a run whose plant is reached over CAN also writes every frame of the vehicle
interface on ``PREFIX/can/frames`` (:class:`~sotif.scenario.record.CanFrame`). Beside each step the
writer puts its Foxglove views (:mod:`sotif.runtime.foxglove`: image annotations, the top-view
scene, the ego transform, the state log, and the road whenever the ego vehicle reaches a new
stretch of it), which the reader leaves alone: a report is rebuilt from the typed messages only.
Every channel carries its message type's JSON schema, named by its title (``sotif.Plan``,
``foxglove.SceneUpdate``, ...). The typed messages are written by json's encoder, which keeps a
NaN as ``NaN`` (a run whose ego state went non-finite plans NaN throughout); the views, most of a
step's JSON and finite, by orjson (:func:`_encode_view`), with the same JSON values.

Crash safety and size: each step's messages form one zstd-compressed MCAP chunk, written and
flushed when the step ends, so a run killed with SIGKILL loses at most the step it was writing
(as unchunked messages flushed per step would), while the views' repetitive JSON shrinks several
fold and every chunk carries a CRC that a reader checks (an unchunked message has none). The
price: a step is on disk only once it is whole, and a chunk per step compresses less than large
chunks would. The log is written under a temporary
name (:func:`partial_path`, ``run.partial.mcap``) and renamed into place when the run ends, so a
run that fails or is killed leaves the previous complete ``run.mcap`` as it was; :func:`read_log`
reads a killed run's partial file up to its last complete message, :func:`load_runs` drops the
incomplete step, and :func:`repair_log` (``sotif replay --repair``) copies it into a well-formed,
indexed log that any MCAP reader opens. A *finished* log (one that ends in MCAP's magic bytes)
must read whole: its data section's CRC is checked, and any unreadable record, a message that is
not JSON or a typed message with missing or mistyped fields is an :class:`~sotif.errors.InputError`
naming the file, the topic and the time (never a silently shortened report).
"""

from __future__ import annotations

import contextlib
import copyreg
import io
import json
import mmap
import multiprocessing
import multiprocessing.util
import os
import pickle
import select
import signal
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator, Mapping, Sequence
from multiprocessing.connection import Connection
from multiprocessing.reduction import DupFd
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from sotif.errors import InputError
from sotif.planning.field import Road
from sotif.runtime.foxglove import LAYOUT_NAME, VIEW_TOPICS, RunViews, SceneSetup, layout, scenario_road
from sotif.scenario.record import (
    INTERFACE_TYPES,
    MESSAGE_TYPES,
    STEP_MESSAGES,
    CanFrame,
    RunInfo,
    RunRecord,
    Step,
    from_json,
    json_default,
    json_schema,
)

SCHEMAS: dict[str, dict[str, Any]] = {tp.TOPIC: json_schema(tp) for tp in MESSAGE_TYPES}
# A run whose plant is reached over CAN also writes these.
INTERFACE_SCHEMAS: dict[str, dict[str, Any]] = {tp.TOPIC: json_schema(tp) for tp in INTERFACE_TYPES}
# What Foxglove draws of each step (sotif.runtime.foxglove); no report reads them.
VIEW_SCHEMAS: dict[str, dict[str, Any]] = {topic: json_schema(tp) for topic, tp in VIEW_TOPICS.items()}
# First path segment of every topic a run writes; anything before it is a run's prefix.
TOPIC_ROOTS = frozenset(topic.strip("/").split("/")[0] for topic in SCHEMAS | INTERFACE_SCHEMAS | VIEW_SCHEMAS)
_OBJECT = {"type": "object"}
_MAGIC = b"\x89MCAP0\r\n"
_METADATA = "sotif"      # the log's own metadata record: what its report is called
_CHUNK_BYTES = 16 * 2 ** 20   # above any step's size: a chunk ends only where a step does


def partial_path(path: str | Path) -> Path:
    """Where the log for ``path`` is written until its run ends: ``run.mcap`` → ``run.partial.mcap``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.partial{path.suffix}")


class RunLogError(OSError):
    """The log's writer process ended without being asked to (killed, out of memory): the run
    cannot be logged any further. An OSError naming the log, as a full disk is: the command says so
    in one line and exits 2."""


# The writer process is forked from a server that has imported the loop once (spawning a fresh
# interpreter per log would cost a second of imports; forking the loop's process would copy its
# ONNX Runtime threads' state).
_PROCESSES = multiprocessing.get_context("forkserver")
# What the writer imports to unpickle the loop's steps (sotif.runtime.loop imports this module).
_PROCESSES.set_forkserver_preload(["sotif.runtime.loop"])


@contextlib.contextmanager
def _main_module_hidden() -> Iterator[None]:
    """While the writer process (and the first time, its fork server) starts: multiprocessing
    would import the caller's main module there, which runs a script's top level once more (a
    script without the ``__main__`` guard fails, one with it is imported for nothing), and the
    writer needs none of it: what it is sent is sotif's."""
    main = sys.modules["__main__"]
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        sys.modules["__main__"] = main


class RunLog:
    """Append-only MCAP writer with one JSON-schema channel per topic, written to
    :func:`partial_path` and renamed to ``path`` by :meth:`close`; a run that ends in an exception
    leaves its log under the partial name (finished, so readable) and ``path`` untouched. Beside the
    log, :meth:`close` writes a Foxglove layout for its runs (``foxglove_layout.json``). ``title``
    is what the log's report is called (``sotif replay`` gives it the same title);
    ``scripted_cases`` what :func:`log_scripted_cases` gives back (the demo's scripted cases, which
    replay runs again: they are deterministic and carry no perception to log).

    The file, its MCAP writer and the Foxglove views belong to a writer process (:class:`_Sink`,
    started once per log), so that building, encoding, compressing and writing a step run beside
    the loop instead of competing with it for the interpreter's lock. On two cores the loop's
    ensemble takes both, and a writer working then slows every member (a thread or a process at
    the lowest priority did, by about 2 ms a step): inside :meth:`keep_off`, which the loop holds
    while its members run, the writer pauses between messages, so it works on the core the loop's
    one-thread stages (rendering, tracking, planning) leave idle. Every method but
    :meth:`write_step_later` returns once the writer process has done it; what it raised is raised
    here; a writer process that has ended is a :class:`RunLogError`. It ends with the pipe: a
    process killed with its log open (inside :meth:`keep_off` too) leaves the log as a kill leaves
    it (every flushed step, no footer)."""

    def __init__(self, path: str | Path, title: str | None = None, scripted_cases: Mapping[str, Any] | None = None):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        if not self.path.parent.is_dir():
            raise InputError("log folder does not exist", source=str(self.path.parent))
        self._conn, child = _PROCESSES.Pipe()
        self._control = _Control()   # its gate is shut while the loop's ensemble runs: the writer waits
        self._frames = _SharedFrames()
        self._process = _PROCESSES.Process(target=_serve, name="sotif-log", daemon=True,
                                           args=(child, self._control, self._frames, self.path, title,
                                                 scripted_cases))
        with _main_module_hidden():
            self._process.start()
        child.close()   # the writer's end lives in the writer only: it sees EOF when this process dies
        # An interpreter that exits with the log open joins the writer, which waits for its next
        # request: closing the pipe first lets it end as if this process had been killed.
        multiprocessing.util.Finalize(self, self._conn.close, exitpriority=10)
        self._closed = False
        self._owed = False         # a step handed over that may not be written yet
        self._handed = 0           # steps handed over
        self.handover_cpu_s = 0.0  # the caller's CPU time handing steps over (what `sotif bench loop` reports)
        self.process_cpu_s = 0.0   # the writer process's on the steps handed over, known once the log is closed
        try:
            self._answer()   # the log is open (or why not)
        except BaseException:
            self._closed = True
            self._process.join()
            self._control.close()
            self._frames.close()
            raise

    def wait(self) -> None:
        """Until the step handed to :meth:`write_step_later` is on disk; what building or writing it
        raised is raised here."""
        if not self._owed:
            return
        while not self._control.written(self._handed):
            # Behind, or failed: what it raised, or its end, makes the pipe readable.
            if select.select([self._conn], [], [], _BEHIND_POLL_S)[0]:
                self._answer()
        self._owed = False

    def _send(self, request: tuple) -> None:
        try:
            self._conn.send_bytes(_pickled(request))
        except (BrokenPipeError, ConnectionResetError):
            raise self._ended() from None

    def _ended(self) -> RunLogError:
        self._process.join()
        return RunLogError(None, f"the log's writer process ended (exit code {self._process.exitcode}); the log "
                                 "holds the steps written before", str(self.partial))

    def _answer(self) -> Any:
        """The writer's answer to the last request: its result, or what it raised, raised here."""
        self._owed = False
        try:
            status, value = self._conn.recv()   # the writer holds the only other end: its death is EOF
        except (EOFError, ConnectionResetError):
            raise self._ended() from None
        if status == "error":
            raise value
        return value

    def _request(self, *request: Any) -> Any:
        self.wait()
        self._send(request)
        return self._answer()

    def write(self, topic: str, t: float, message: dict[str, Any]) -> None:
        """One JSON message; a known topic (after the run prefix) gets its message type's schema."""
        self._request("write", topic, t, message)

    def write_info(self, prefix: str, info: RunInfo) -> None:
        # The scene is set up here, where the run's scenario is registered (a plugin registered at
        # run time is unknown to the writer process).
        prefix = prefix.rstrip("/")
        self._request("write_info", prefix, info, scenario_road(split_topic(prefix + RunInfo.TOPIC)[0], info))

    def write_step(self, prefix: str, step: Step) -> None:
        """Every message of ``step`` on the run's topics and its Foxglove views, then :meth:`end_step`."""
        self._request("write_step", prefix, step, [])

    def write_step_later(self, prefix: str, make_step: Callable[[np.ndarray | None], Step],
                         frames: Sequence[CanFrame] = (), image: np.ndarray | None = None) -> None:
        """:meth:`write_frames` of ``frames`` and :meth:`write_step` of ``make_step(image)``, returning
        at once: ``make_step`` (a module-level function or a partial of one, with what it reads) is
        pickled and handed to the writer process, which calls it, so that building, encoding,
        compressing and writing a step overlap the loop's next one. ``image`` (a camera frame)
        travels through memory the two processes share, not the pipe. The step handed over before
        is on disk first (this waits for it; what its building or writing raised is raised here),
        so a killed run loses at most this step, and a run holds at most one step in memory beyond
        its own."""
        self.wait()
        start = time.thread_time()
        try:
            frame = None if image is None else self._frames.put(image)
            self._send(("write_made_step", prefix, make_step, list(frames), frame))
            self._handed += 1
            self._owed = True
        finally:
            self.handover_cpu_s += time.thread_time() - start

    @contextlib.contextmanager
    def keep_off(self) -> Iterator[None]:
        """While this lasts the writer process pauses (between messages): the loop wraps its
        ensemble in it, which takes every core, so the writer works only on the core the loop's
        one-thread stages leave idle."""
        self._control.shut()
        try:
            yield
        finally:
            self._control.open()

    def write_frames(self, prefix: str, t: float, frames: Sequence[CanFrame]) -> None:
        """The vehicle interface's frames of the step at ``t`` (before :meth:`write_step` flushes it)."""
        self._request("write_frames", prefix, t, list(frames))

    def end_step(self) -> None:
        """Close the step's chunk and push it to the OS: after this a SIGKILL cannot lose it."""
        self._request("end_step")

    def _finish(self, complete: bool) -> None:
        """Finish the log; ``complete``: rename it into place and write its layout."""
        self._control.open()
        self._closed = True
        self._frames.close()
        try:
            self.process_cpu_s = self._request("finish", complete)
        finally:
            self._conn.close()
            self._process.join()
            self._control.close()

    def close(self) -> None:
        """Finish the log, rename it into place and write its Foxglove layout beside it."""
        if not self._closed:
            try:
                self.wait()
            except BaseException:
                # A step that could not be written: the log stays under its partial name.
                with contextlib.suppress(Exception):
                    self._finish(complete=False)
                raise
            self._finish(complete=True)

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        elif not self._closed:
            # The step the writer had when the run failed, and the writer itself: the run's error is
            # the one to see. A failed run's log stays under its partial name; the last good one stays too.
            with contextlib.suppress(Exception):
                self.wait()
            with contextlib.suppress(Exception):
                self._finish(complete=False)


class _Sink:
    """What the writer process owns: the partial log file, its MCAP writer and the runs' views.
    Its methods are :class:`RunLog`'s requests."""

    def __init__(self, path: Path, title: str | None, scripted_cases: Mapping[str, Any] | None,
                 gate: Callable[[], None] = lambda: None, frames: _SharedFrames | None = None):
        from mcap.writer import CompressionType, Writer

        self._gate = gate   # called between messages: returns once the loop lets the writer work
        self._frames = frames
        self._steps_cpu_s = 0.0   # building and writing the steps handed over, not the set-up
        self.path = path
        self.partial = partial_path(path)
        try:
            self._file = open(self.partial, "wb")
        except OSError as exc:
            raise InputError(f"cannot write the log ({exc.strerror})", source=str(self.partial)) from None
        # One compressed chunk per step (end_step closes it): see the module docstring.
        self._writer = Writer(self._file, chunk_size=_CHUNK_BYTES, compression=CompressionType.ZSTD,
                              use_statistics=True, use_summary_offsets=True, enable_crcs=True,
                              enable_data_crcs=True)
        self._writer.start(profile="", library="sotif")
        metadata = {} if title is None else {"title": title}
        if scripted_cases is not None:
            metadata["scripted_cases"] = json.dumps(scripted_cases, sort_keys=True)
        if metadata:
            self._writer.add_metadata(_METADATA, metadata)
        self._file.flush()   # from here on the partial log reads as an MCAP file, if an empty one
        self._channels: dict[str, int] = {}
        self._runs: list[str] = []                  # in the order their info was written
        self._views: dict[str, RunViews] = {}       # by prefix

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            key = split_topic(topic)[1]
            schema = SCHEMAS.get(key) or VIEW_SCHEMAS.get(key) or INTERFACE_SCHEMAS.get(key, _OBJECT)
            schema_id = self._writer.register_schema(
                name=schema.get("title", topic.strip("/").replace("/", ".")), encoding="jsonschema",
                data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=schema_id)
        return self._channels[topic]

    def write(self, topic: str, t: float, message: Any) -> None:
        run, key = split_topic(topic)
        if key == RunInfo.TOPIC and run not in self._runs:
            self._runs.append(run)
        stamp = int(round(t * 1e9))
        encode = _encode_view if key in VIEW_SCHEMAS else _encode
        self._writer.add_message(self._channel(topic), log_time=stamp, publish_time=stamp,
                                 data=encode(message))
        self._gate()   # before whatever comes next is built: a view, the next message, the chunk

    def write_info(self, prefix: str, info: RunInfo, road: Road) -> None:
        self.write(prefix + RunInfo.TOPIC, 0.0, info)
        self._views[prefix] = RunViews(SceneSetup.of(split_topic(prefix + RunInfo.TOPIC)[0], info, road))

    def write_frames(self, prefix: str, t: float, frames: Sequence[CanFrame]) -> None:
        for frame in frames:
            self.write(prefix.rstrip("/") + CanFrame.TOPIC, t, frame)

    def write_step(self, prefix: str, step: Step, frames: Sequence[CanFrame]) -> None:
        """``frames``, every message of ``step`` and its views, then :meth:`end_step`."""
        self.write_frames(prefix, step.t, frames)
        prefix = prefix.rstrip("/")
        for name, (tp, many) in STEP_MESSAGES.items():
            value = getattr(step, name)
            for message in (value if many else [] if value is None else [value]):
                self.write(prefix + tp.TOPIC, step.t, message)
        if prefix not in self._views:   # a run written without its info: the default road and planner
            self._views[prefix] = RunViews(SceneSetup(split_topic(prefix + RunInfo.TOPIC)[0]))
        for topic, message in self._views[prefix].messages(step):
            self.write(prefix + topic, step.t, message)
        self.end_step()

    def write_made_step(self, prefix: str, make_step: Callable[[np.ndarray | None], Step],
                        frames: Sequence[CanFrame], frame: tuple | None) -> None:
        self._gate()
        start = time.process_time()
        self.write_step(prefix, make_step(None if frame is None else self._frames.get(*frame)), frames)
        self._steps_cpu_s += time.process_time() - start

    def end_step(self) -> None:
        self._writer.flush()

    def abandon(self) -> None:
        """The loop's process is gone: SIGKILL's semantics, what a step had not flushed is lost and
        the flushed chunks stay, no footer."""
        self._file.close()

    def finish(self, complete: bool) -> float:
        """Finish the log (renamed into place with its layout where ``complete``); the CPU time that
        building and writing the steps handed over took."""
        try:
            self._writer.finish()
        finally:
            self._file.close()
        if complete:
            os.replace(self.partial, self.path)
            if self._runs:
                target = self.path.parent / LAYOUT_NAME
                partial_path(target).write_text(json.dumps(layout(self._runs), indent=1) + "\n", encoding="utf-8")
                os.replace(partial_path(target), target)
        return self._steps_cpu_s


def _array(data: bytes, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(data, dtype).reshape(shape).copy()


def _reduce_array(array: np.ndarray):
    if array.dtype.hasobject:   # its bytes are pointers
        return array.__reduce_ex__(pickle.DEFAULT_PROTOCOL)
    return _array, (array.tobytes(), array.dtype.str, array.shape)


# A step's record holds a few dozen small arrays, which numpy's own pickling takes about a fifth
# longer over, on the loop's thread; the values, dtype and shape come back the same.
_PIPE_REDUCERS = {**copyreg.dispatch_table, np.ndarray: _reduce_array}


def _pickled(request: tuple) -> memoryview:
    """A request to the writer process as the bytes it unpickles."""
    out = io.BytesIO()
    pickler = pickle.Pickler(out, pickle.DEFAULT_PROTOCOL)
    pickler.dispatch_table = _PIPE_REDUCERS
    pickler.dump(request)
    return out.getbuffer()


class _SharedFile:
    """A file two processes map (unnamed, in memory where /dev/shm is), created by the loop's
    process; pickled into the writer's arguments, it takes the open file along."""

    def __init__(self, fd: int | None = None):
        if fd is None:
            shm = Path("/dev/shm")
            self._file = tempfile.TemporaryFile(dir=shm if shm.is_dir() and os.access(shm, os.W_OK) else None)
            fd = self._file.fileno()
        else:
            self._file = None
        self._fd = fd
        self._map: mmap.mmap | None = None

    def __reduce__(self):
        return type(self)._inherited, (DupFd(self._fd),)

    @classmethod
    def _inherited(cls, dup):
        return cls(dup.detach())

    def _mapped(self, nbytes: int) -> mmap.mmap:
        if self._map is None or len(self._map) < nbytes:
            if os.fstat(self._fd).st_size < nbytes:
                os.ftruncate(self._fd, nbytes)   # the other process maps the file anew when it no longer fits
            self._map = mmap.mmap(self._fd, os.fstat(self._fd).st_size)
        return self._map

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
        if self._file is None:
            os.close(self._fd)
        else:
            self._file.close()


class _SharedFrames(_SharedFile):
    """Camera frames from the loop's process to the writer's, one at a time: copying a frame in
    costs the loop a fraction of pickling it through the pipe. One frame suffices: the loop puts
    the next only once the writer has written the step before."""

    def put(self, image: np.ndarray) -> tuple[tuple[int, ...], str]:
        """``image`` into the shared file; what :meth:`get` needs to read it back."""
        image = np.ascontiguousarray(image)
        np.copyto(np.ndarray(image.shape, image.dtype, buffer=self._mapped(image.nbytes)), image)
        return image.shape, image.dtype.str

    def get(self, shape: tuple[int, ...], dtype: str) -> np.ndarray:
        """The frame :meth:`put` put there (a view of the shared file: valid until the next)."""
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        return np.ndarray(shape, dtype, buffer=self._mapped(nbytes))


class _Control(_SharedFile):
    """Two bytes both processes map: the gate (open while the writer may work) and the count,
    modulo 256, of the steps the writer has written. Reading and setting them takes neither process
    into the kernel, where a multiprocessing Event's set waits until the waiting writer has woken
    (0.2 ms a step on the loop's thread, measured) and an answer through the pipe takes a system
    call each way. Opening the gate also writes a byte to a pipe the paused writer waits on (never
    waiting for it to wake: the write does not block, and a full pipe means wake-ups are pending)."""

    _GATE, _DONE = 0, 1

    def __init__(self, fd: int | None = None, wake: int | None = None):
        super().__init__(fd)
        self._flags = self._mapped(2)
        if wake is None:   # the loop's side, which creates it open
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_w, False)
            self._flags[self._GATE] = 1
        else:
            self._wake_r, self._wake_w = wake, None

    def __reduce__(self):
        return _Control._inherited, (DupFd(self._fd), DupFd(self._wake_r))

    @classmethod
    def _inherited(cls, dup, wake_dup):
        return cls(dup.detach(), wake_dup.detach())

    def shut(self) -> None:
        self._flags[self._GATE] = 0

    def open(self) -> None:
        self._flags[self._GATE] = 1
        with contextlib.suppress(BlockingIOError):
            os.write(self._wake_w, b"\0")

    def wait_open(self, conn: Connection, timeout_s: float) -> None:
        """Until the gate is open; :class:`_Abandoned` where ``conn`` turns readable meanwhile
        (requests and answers alternate, so while one is being done nothing else arrives: a readable
        pipe is the loop's process gone, killed inside keep_off with the gate shut)."""
        while not self._flags[self._GATE]:
            ready, _, _ = select.select([self._wake_r, conn], [], [], timeout_s)
            if conn in ready:
                raise _Abandoned
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)   # every wake-up pending: the gate is read again below

    def mark_written(self, count: int) -> None:
        self._flags[self._DONE] = count & 0xFF

    def written(self, count: int) -> bool:
        return self._flags[self._DONE] == count & 0xFF

    def close(self) -> None:
        super().close()
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)


class _Abandoned(Exception):
    """The loop's process is gone while the writer waited to go on."""


_ABANDONED_POLL_S = 0.2   # the longest a paused writer waits before it reads the gate again
_BEHIND_POLL_S = 0.0002   # how often the loop, waiting for a step to be written, looks again


def _serve(conn: Connection, control: _Control, frames: _SharedFrames, path: Path, title: str | None,
           scripted_cases: Mapping[str, Any] | None) -> None:
    """The writer process: one :class:`_Sink` doing ``conn``'s requests in order, each answered
    ("ok", result) or ("error", what it raised), until ``finish`` or the end of the pipe (the log's
    process has died: the log stays as it is, every flushed step on disk). A step handed over
    (``write_made_step``) is answered only where it fails: once it is written, the count of steps
    written in ``control`` says so."""
    # Ctrl-C and a terminating signal reach the whole process group: the loop's process handles
    # them and finishes the log, which this process must outlive to do.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    def gate() -> None:
        control.wait_open(conn, _ABANDONED_POLL_S)

    steps = 0   # handed over, as the loop counts them: a step that failed is counted too
    sink = None
    request: tuple = ("open",)
    while True:
        try:
            if sink is None:
                result = _Sink(path, title, scripted_cases, gate, frames)
            else:
                if request[0] == "write_made_step":
                    steps += 1
                result = getattr(sink, request[0])(*request[1:])
        except _Abandoned:
            sink.abandon()
            return
        except Exception as exc:  # noqa: BLE001 - whatever the request raised is the log's caller's to see
            if isinstance(exc, OSError) and exc.filename is None:
                exc = OSError(exc.errno, exc.strerror, str(partial_path(path)))   # a full disk: name the file
            try:
                conn.send(("error", exc))
            except Exception:  # noqa: BLE001 - an exception that does not pickle: its text does
                conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
            if sink is None or request[0] == "finish":
                return
        else:
            if sink is None:
                sink, result = result, None
            if request[0] == "write_made_step":
                control.mark_written(steps)
            else:
                conn.send(("ok", result))
            if request[0] == "finish":
                return
        try:
            request = pickle.loads(conn.recv_bytes())
        except EOFError:
            sink.abandon()
            return


def _encode(message: Any) -> bytes:
    return json.dumps(message, separators=(",", ":"), default=json_default).encode()


def _encode_view(message: Any) -> bytes:
    """A Foxglove view as :func:`_encode` writes it (the same JSON values), through orjson: the
    views are most of a step's JSON, which orjson encodes about five times faster. Dataclasses go
    through ``json_default`` as in :func:`_encode` (orjson's own form would keep their None fields
    and Python names). orjson writes a NaN or an infinity as ``null`` where json writes ``NaN``;
    the views' numbers are finite but for a run whose ego state went non-finite (its fallback plan
    is NaN throughout), and no view holds a None, so a ``null`` in orjson's output sends the view
    to :func:`_encode`, and a log never differs by the encoder (a text holding "null" is merely
    encoded twice)."""
    data = orjson.dumps(message, default=json_default, option=orjson.OPT_PASSTHROUGH_DATACLASS)
    return _encode(message) if b"null" in data else data


def split_topic(topic: str) -> tuple[str, str]:
    """(run name, topic within the run): ``/puadm/plan`` → ("puadm", "/plan"); no prefix → "run"."""
    parts = topic.strip("/").split("/")
    if parts[0] in TOPIC_ROOTS or len(parts) == 1:
        return "run", "/" + "/".join(parts)
    return parts[0], "/" + "/".join(parts[1:])


def _records(path: Path) -> Iterator[Any]:
    """Every readable MCAP record of ``path``: a finished log whole (or an InputError), a killed
    run's up to its first incomplete record."""
    from mcap.stream_reader import CRCValidationError, StreamReader

    if not path.is_file():
        raise InputError("log not found", source=str(path))
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(_MAGIC))
        if head != _MAGIC:
            if _MAGIC.startswith(head):
                return   # a run killed before its log's header reached the disk: no records
            raise InputError("not an MCAP file", source=str(path))
        f.seek(max(size - len(_MAGIC), 0))
        finished = size >= 2 * len(_MAGIC) and f.read() == _MAGIC
        if finished:
            _check_summary(f, size, path)
        f.seek(0)
        # No record of a log is larger than the log: a corrupted length fails here, not in memory.
        records = StreamReader(f, skip_magic=False, validate_crcs=True, record_size_limit=size).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except CRCValidationError:   # a chunk or the data section: bytes changed after they were written
                raise InputError("corrupted log: its data does not match its CRC", source=str(path)) from None
            except Exception as exc:  # noqa: BLE001 - a tail cut by a kill surfaces as one of several reader errors
                if finished:
                    raise InputError(f"corrupted log: unreadable record near byte {f.tell()} "
                                     f"({type(exc).__name__})", source=str(path)) from None
                return
            yield record


def _check_summary(f, size: int, path: Path) -> None:
    """The summary section of a finished log against its footer's CRC: the reader here streams the
    data section, but a seeking reader (Foxglove) trusts the summary's indexes and schemas."""
    import struct
    import zlib

    footer = size - len(_MAGIC) - 29   # opcode, length, summary start, summary offset start, CRC
    f.seek(footer)
    opcode, _, summary_start, _, crc = struct.unpack("<BQQQI", f.read(29))
    if opcode != 0x02 or summary_start > footer:
        raise InputError("corrupted log: its footer is unreadable", source=str(path))
    f.seek(summary_start)
    if summary_start and crc and zlib.crc32(f.read(footer + 25 - summary_start)) != crc:
        raise InputError("corrupted log: its summary does not match its CRC", source=str(path))


def read_log(path: str | Path) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """(topic, time s, message) of every complete message, also of a log cut short by a kill."""
    from mcap.records import Channel, Message

    path = Path(path)
    channels: dict[int, str] = {}
    for record in _records(path):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            if record.channel_id not in channels:
                raise InputError(f"corrupted log: a message on channel {record.channel_id}, which it never "
                                 "declared", source=str(path))
            topic, t = channels[record.channel_id], record.log_time / 1e9
            try:
                message = json.loads(record.data)
            except (ValueError, RecursionError):
                raise InputError(f"{topic} at t={t:.3f} s: the message is not JSON", source=str(path)) from None
            yield topic, t, message


def _metadata(path: str | Path) -> dict[str, str]:
    from mcap.records import Metadata

    for record in _records(Path(path)):
        if isinstance(record, Metadata) and record.name == _METADATA:
            return dict(record.metadata)
    return {}


def log_title(path: str | Path) -> str | None:
    """What a log's report is called, where its writer said so (:class:`RunLog` ``title``)."""
    return _metadata(path).get("title")


def log_scripted_cases(path: str | Path) -> dict[str, Any] | None:
    """The scripted cases a log's report shows beside its runs (:class:`RunLog` ``scripted_cases``)."""
    text = _metadata(path).get("scripted_cases")
    if text is None:
        return None
    try:
        cases = json.loads(text)
    except json.JSONDecodeError:
        raise InputError("the log's scripted-case metadata is not JSON", source=str(path)) from None
    if not isinstance(cases, dict):
        raise InputError("the log's scripted-case metadata is not an object", source=str(path))
    return cases


def repair_log(source: str | Path, target: str | Path) -> Path:
    """A well-formed, indexed copy of ``source`` at ``target`` (every complete message, the same
    topics, schemas and times): what makes a killed run's partial log open in any MCAP reader."""
    source, target = Path(source), Path(target)
    if source.resolve() in {target.resolve(), partial_path(target).resolve()}:
        raise InputError(f"a repaired copy cannot replace the log it is made from: write it elsewhere than {target}",
                         source=str(source))
    with RunLog(target, title=log_title(source), scripted_cases=log_scripted_cases(source)) as log:
        for topic, t, message in read_log(source):
            log.write(topic, t, message)
    return log.path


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

"""The frame loop every batch job shares (frames → ensemble objects → JSONL), and ``sotif detect``.

:func:`detect_frames` is the one place that runs the ensemble over a sequence of frames, records a
frame that failed and writes ``detections.jsonl``; ``sotif detect`` (:func:`run_detect`), ``sotif
evaluate`` and ``sotif ensemble evaluate`` all iterate it. :func:`detect_dataset_frames` runs it
over a labelled dataset in shards on any backend of :mod:`sotif.parallel` and gives the frames
back in the dataset's order, so what a command writes does not depend on where they ran.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import sys
import time
import zipfile
from collections.abc import Iterable, Iterator, Sequence, Sized
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sotif.data.datasets import GroundTruth
from sotif.data.records import JsonlWriter, error_record, frame_record
from sotif.data.sources import Frame, FrameSource, read_image
from sotif.errors import InputError
from sotif.interrupts import raise_if_interrupted
from sotif.outputs import atomic_output, prepare_out_dir, write_text_atomic
from sotif.parallel import Executor, TaskError, Throughput, worker_name
from sotif.perception.ensemble import Ensemble
from sotif.perception.render import VideoWriter, draw_objects
from sotif.quantify.scores import SCORES
from sotif.quantify.types import EnsembleObjects, MemberDetections


@dataclass
class DetectedFrame:
    """One frame through the ensemble: each member's detections (after NMS) and the merged objects
    (Algorithm 1), or, for a frame that failed, ``error`` and no objects."""

    frame: Frame
    members: list[MemberDetections] | None
    objects: EnsembleObjects | None

    @property
    def source(self) -> str:
        return self.frame.source

    @property
    def index(self) -> int:
        return self.frame.index

    @property
    def error(self) -> str | None:
        return self.frame.error


class DatasetFrames:
    """A labelled dataset's images as a frame source, in the dataset's order (or only the frames at
    ``indices``: a shard); an unreadable image is a frame with ``error`` set, and every frame keeps
    its index in the dataset and the size its labels were read with."""

    def __init__(self, ground_truth: GroundTruth, indices: Sequence[int] | None = None):
        self.indices = range(len(ground_truth.frames)) if indices is None else sorted(indices)
        # Only the frames of the shard: it is pickled to the worker that runs it.
        self.frames = {index: ground_truth.frames[index] for index in self.indices}

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def keys(self) -> list[tuple[str, int]]:
        """Each frame's image and index, as a journal checks a shard it holds."""
        return [(self.frames[index].source, index) for index in self.indices]

    def __iter__(self) -> Iterator[Frame]:
        for index in self.indices:
            frame = self.frames[index]
            size = (frame.width, frame.height)
            try:
                yield Frame(frame.source, index, read_image(frame.source), size=size)
            except InputError as exc:
                yield Frame(frame.source, index, None, str(exc), size=size)


def detect_frames(ensemble: Ensemble, frames: Iterable[Frame], *, writer: JsonlWriter | None = None,
                  progress: bool = False, skip_failures: bool = True,
                  record_timing: bool = False) -> Iterator[DetectedFrame]:
    """Run ``ensemble`` on every frame, yielding each as it completes; ``writer`` gets its line.

    A frame that could not be read, or (with ``skip_failures``) on which the ensemble raised
    :class:`InputError`, is yielded with ``error`` set and its line says why; the run goes on.
    Without ``skip_failures`` the error propagates: a lone image or a video is the whole job's input.
    ``record_timing`` adds the ensemble's wall time to each line (``ensemble_ms``).
    """
    total = len(frames) if isinstance(frames, Sized) else 0  # a video may not know its length: 0
    for frame in tqdm(frames, total=total or None, desc="detect", unit="frame", disable=not progress):
        raise_if_interrupted()
        if frame.error is None:
            try:
                started = time.perf_counter()
                members = ensemble.member_detections(frame.image)
                objects = ensemble.merge(members)
                elapsed_ms = (time.perf_counter() - started) * 1e3
            except InputError as exc:
                if not skip_failures:
                    raise
                frame = replace(frame, error=str(exc))
        if frame.error is not None:
            if writer is not None:
                writer.write(error_record(frame.source, frame.index, frame.error))
            yield DetectedFrame(frame, None, None)
            continue
        width, height = frame.size or (frame.image.shape[1], frame.image.shape[0])
        timing = {"ensemble_ms": round(elapsed_ms, 3)} if record_timing else {}
        if writer is not None:
            writer.write(frame_record(frame.source, frame.index, width, height, objects, **timing))
        yield DetectedFrame(frame, members, objects)


@contextlib.contextmanager
def detections_output(path: str | Path | None) -> Iterator[JsonlWriter | None]:
    """The writer of a job's ``detections.jsonl`` (None: no file), put in place only when the job
    ends without an error (:func:`~sotif.outputs.atomic_output`): a failed job leaves the
    previous file as it was."""
    if path is None:
        yield None
        return
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder; name the detections file to write", source=str(path))
    if not path.parent.is_dir():
        raise InputError(f"the folder {path.parent} does not exist", source=str(path))
    with atomic_output(path) as partial, JsonlWriter(partial) as writer:
        yield writer


def require_some_frame(succeeded: int, errors: Sequence, source: str) -> None:
    """The batch rule (README "Exit status"): a job in which no frame succeeded produced nothing,
    which is bad input, not a result; raised before its outputs are put in place."""
    if succeeded == 0 and errors:
        first = errors[0]
        reason = first["error"] if isinstance(first, dict) else str(first)
        raise InputError(f"no frame could be processed ({len(errors)} failed; the first: {reason})", source=source)


# Frames per unit of work on a pool or cluster: each shard costs one round trip (tens of ms on
# Ray) and an interrupted run loses at most the shards in flight.
SHARD_FRAMES = 8


class _Lines:
    """A writer that keeps a shard's detection lines, for the driver to write in frame order."""

    def __init__(self):
        self.records: list[dict] = []

    def write(self, record: dict) -> None:
        self.records.append(record)


@dataclass(frozen=True)
class DetectedShard:
    """A shard's frames through the ensemble (their pixels left behind), their lines, and where and
    how long it ran."""

    detected: list[DetectedFrame]
    lines: list[dict]
    worker: str
    seconds: float


class ImageFiles:
    """Image files as a frame source, the first being frame ``first``: a shard of a folder. An
    unreadable image is a frame with ``error`` set."""

    def __init__(self, paths: Sequence[str | Path], first: int = 0):
        self.paths = [str(path) for path in paths]
        self.first = first

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def keys(self) -> list[tuple[str, int]]:
        """Each frame's image and index, as a journal checks a shard it holds."""
        return [(path, index) for index, path in enumerate(self.paths, self.first)]

    def __iter__(self) -> Iterator[Frame]:
        for index, path in enumerate(self.paths, self.first):
            try:
                yield Frame(path, index, read_image(path))
            except InputError as exc:
                yield Frame(path, index, None, str(exc))


JOURNAL_FORMAT = "sotif-shards/2"
JOURNAL_SETTINGS = "settings.json"
SHARD_SUFFIX = ".npz"
# The array fields of EnsembleObjects, each with its dtype kind and shape in M objects, C classes
# and T members: a crafted file must not hand the scorer arrays that disagree.
_OBJECT_ARRAYS = (("boxes", "f", ("M", 4)), ("box_std", "f", ("M", 4)), ("probs", "f", ("M", "C")),
                  ("detected", "i", ("M",)), ("entropy", "f", ("M",)), ("penalized_entropy", "f", ("M",)),
                  ("level", "i", ("M",)), ("member_index", "i", ("M", "T")))


class ShardFileError(ValueError):
    """A journal's shard file that is not a shard this run can take."""


def write_shard(path: Path, shard: DetectedShard) -> None:
    """``shard`` at ``path``, atomically, with no pickle in it: an uncompressed ``.npz`` of its
    arrays, bit for bit, each field of every frame's members and objects in one array (numpy
    writes and reads each array as a file of the archive: a dozen a shard, not one per frame and
    member), and its frames, their rows, its lines and member names as JSON (``shard.json``)."""
    columns: dict[str, list[np.ndarray]] = {}

    def add(key: str, value) -> None:
        columns.setdefault(key, []).append(np.asarray(value))

    frames = []
    for done in shard.detected:
        entry = {"source": done.frame.source, "index": done.frame.index, "error": done.frame.error,
                 "size": done.frame.size, "members": None, "objects": None}
        if done.members is not None:
            entry["members"] = [[m.member, m.name, len(m)] for m in done.members]
            for m in done.members:
                add("member.boxes", m.boxes)
                add("member.probs", m.probs)
        if done.objects is not None:
            objects = done.objects
            entry["objects"] = {"rows": len(objects), "members": objects.members,
                                "class_names": list(objects.class_names), "score": objects.score,
                                "member_entropy": objects.member_entropy is not None,
                                "score_values": list(objects.score_values)}
            for name, _, _ in _OBJECT_ARRAYS:
                add(f"objects.{name}", getattr(objects, name))
            if objects.member_entropy is not None:
                add("objects.member_entropy", objects.member_entropy)
            for name, values in objects.score_values.items():
                add(f"objects.score.{name}", values)
        frames.append(entry)
    meta = {"format": JOURNAL_FORMAT, "worker": shard.worker, "seconds": shard.seconds, "lines": shard.lines,
            "frames": frames}
    arrays = {key: np.concatenate(parts) for key, parts in columns.items()}
    arrays["shard.json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_output(path) as partial, open(partial, "wb") as f:
        np.savez(f, **arrays)


def read_shard(path: Path) -> DetectedShard:
    """The shard :func:`write_shard` wrote at ``path``, its arrays bit for bit. Nothing in the file
    is executed (``allow_pickle=False``), nothing is decompressed (a stored archive: its size bounds
    what is read), every array's dtype and shape is checked and every row belongs to a frame;
    anything else raises :class:`ShardFileError` saying what is wrong."""
    try:
        with zipfile.ZipFile(path) as archive:
            if any(info.compress_type != zipfile.ZIP_STORED for info in archive.infolist()):
                raise ShardFileError("compressed entries")
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        raw = arrays.pop("shard.json")
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ShardFileError("shard.json is not bytes")
        meta = json.loads(raw.tobytes().decode("utf-8"))
        if meta["format"] != JOURNAL_FORMAT:
            raise ShardFileError(f"format {meta['format']!r}")
        rows = _Rows(arrays)
        detected = [_read_frame(k, entry, rows) for k, entry in enumerate(meta["frames"])]
        rows.check_all_taken()
        lines = meta["lines"]
        if not (isinstance(lines, list) and all(isinstance(line, dict) for line in lines)):
            raise ShardFileError("lines are not records")
        return DetectedShard(detected, lines, str(meta["worker"]), float(meta["seconds"]))
    except ShardFileError:
        raise
    except (OSError, EOFError, MemoryError, zipfile.BadZipFile, KeyError, IndexError, TypeError, ValueError,
            AttributeError, InputError) as exc:   # ValueError: bad JSON or UTF-8, a pickled array, a bad header
        raise ShardFileError(f"{type(exc).__name__}: {exc}") from None


class _Rows:
    """A shard file's arrays, handed out a frame's rows at a time, each checked for its dtype kind
    and shape (named sizes, as in :data:`_OBJECT_ARRAYS`: T is the frame's member count, the
    others taken from the first array of the frame that has them)."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = arrays
        self.taken = dict.fromkeys(arrays, 0)

    def take(self, key: str, count: int, kind: str, shape: tuple, sizes: dict[str, int]) -> np.ndarray:
        value = self.arrays[key]
        start = self.taken[key]
        self.taken[key] = start + count
        if value.dtype.kind != kind or value.ndim != len(shape) or self.taken[key] > len(value):
            raise ShardFileError(f"{key}: {value.dtype} of shape {value.shape}, short of its frames' rows")
        value = value[start:start + count]
        for axis, want in zip(value.shape, shape):
            if (sizes.setdefault(want, axis) if isinstance(want, str) else want) != axis:
                raise ShardFileError(f"{key}: rows of shape {value.shape}, expected {shape} with {sizes}")
        return value

    def check_all_taken(self) -> None:
        left = [key for key, value in self.arrays.items() if self.taken[key] != len(value)]
        if left:
            raise ShardFileError(f"{', '.join(left)}: rows of no frame")


def _read_frame(k: int, entry: dict, rows: _Rows) -> DetectedFrame:
    size = None if entry["size"] is None else tuple(int(v) for v in entry["size"])
    error = entry["error"]
    frame = Frame(str(entry["source"]), int(entry["index"]), None, None if error is None else str(error), size)
    if (entry["members"] is None) != (entry["objects"] is None) or (entry["objects"] is None) == (error is None):
        raise ShardFileError(f"frame {k}: detections and error do not go together")
    if error is not None:
        return DetectedFrame(frame, None, None)
    members = []
    for member, name, count in entry["members"]:
        sizes = {"N": int(count)}
        members.append(MemberDetections(rows.take("member.boxes", sizes["N"], "f", ("N", 4), sizes),
                                        rows.take("member.probs", sizes["N"], "f", ("N", "C"), sizes),
                                        int(member), str(name)))
    about = entry["objects"]
    count = int(about["rows"])
    sizes = {"M": count, "T": len(members)}
    fields = {name: rows.take(f"objects.{name}", count, kind, shape, sizes) for name, kind, shape in _OBJECT_ARRAYS}
    member_rows = fields["member_index"]   # each object's row in each member's detections, or -1
    if not (about["members"] == len(members) and np.isin(fields["level"], (0, 1, 2)).all()
            and (member_rows >= -1).all() and (member_rows < np.array([len(m) for m in members])).all()
            and about["score"] in SCORES):
        raise ShardFileError(f"frame {k}: members, levels, member rows or score out of range")
    member_entropy = (rows.take("objects.member_entropy", count, "f", ("M",), sizes) if about["member_entropy"]
                      else None)
    score_values = {str(name): rows.take(f"objects.score.{name}", count, "f", ("M",), sizes)
                    for name in about["score_values"]}
    objects = EnsembleObjects(**fields, members=len(members), class_names=tuple(str(c) for c in about["class_names"]),
                              member_entropy=member_entropy, score_values=score_values, score=about["score"])
    return DetectedFrame(frame, members, objects)


def check_shard(shard: DetectedShard, keys: Sequence[tuple[str, int]]) -> None:
    """Refuse ``shard`` unless it holds the frames ``keys`` (source, index), in order, a line each."""
    held = [(done.source, done.index) for done in shard.detected]
    if held != list(keys) or [(line.get("source"), line.get("frame")) for line in shard.lines] != held:
        raise ShardFileError("its frames or lines are not those of this shard")


class ShardJournal:
    """The finished shards of one run, in the folder ``<output>.shards`` beside its output: each
    shard's frames and lines in a file of their own, written atomically as the shard comes back,
    so an interrupted run (Ctrl-C, SIGTERM, a killed driver) keeps every finished shard and a rerun
    with the same settings takes them instead of running them again. ``settings`` are what decide
    the shards' contents (the ensemble's fingerprint, the frames, the shard size); a folder holding
    shards of other settings is refused. :meth:`remove` once the output is in place."""

    def __init__(self, output: str | Path, settings: dict):
        output = Path(output)
        self.folder = output.with_name(output.name + ".shards")
        self.settings = {"format": JOURNAL_FORMAT, "shard_frames": SHARD_FRAMES, **settings}
        stored_path = self.folder / JOURNAL_SETTINGS
        if stored_path.exists():
            try:
                stored = json.loads(stored_path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise InputError("not a shard journal's settings; delete its folder", source=str(stored_path)) from None
            if stored != self.settings and self._files():
                changed = sorted(k for k in stored.keys() | self.settings.keys()
                                 if stored.get(k) != self.settings.get(k))
                raise InputError(f"holds {len(self._files())} finished shard(s) of an interrupted run with other "
                                 f"{', '.join(changed)}; rerun with those settings to resume it, or delete the "
                                 "folder to start afresh", source=str(self.folder))
            if stored == self.settings:
                return
        self.folder.mkdir(exist_ok=True)
        write_text_atomic(stored_path, json.dumps(self.settings, indent=2) + "\n")

    def _files(self) -> list[Path]:
        return sorted(self.folder.glob("shard-" + "[0-9]" * 6 + SHARD_SUFFIX))

    def _path(self, index: int) -> Path:
        return self.folder / f"shard-{index:06d}{SHARD_SUFFIX}"

    def finished(self, shards: Sequence[DatasetFrames | ImageFiles]) -> dict[int, DetectedShard]:
        """The shards of ``shards`` the journal holds, by index. A file that does not load as that
        shard (damaged, crafted, of other frames) is reported on stderr and run again: the journal
        only saves work, and a run from it gives what a run without it would."""
        out = {}
        for index, expected in enumerate(shards):
            path = self._path(index)
            if not path.exists():
                continue
            try:
                shard = read_shard(path)
                check_shard(shard, expected.keys)
            except ShardFileError as exc:
                print(f"sotif: warning: {path}: not a finished shard of this run ({exc}); running it again",
                      file=sys.stderr)
                continue
            out[index] = shard
        return out

    def record(self, index: int, shard: DetectedShard) -> None:
        write_shard(self._path(index), shard)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


@contextlib.contextmanager
def resumable_detections(path: str | Path | None, ensemble: Ensemble, frames: Sequence[object], *,
                         record_timing: bool = False) -> Iterator[tuple[JsonlWriter | None, ShardJournal | None]]:
    """The writer of ``detections.jsonl`` at ``path`` (:func:`detections_output`) and the
    :class:`ShardJournal` beside it of a run of ``ensemble`` over ``frames`` (what identifies each
    frame: its path, or its path and size); no file, no journal. The journal is removed once the
    file is in place or the run is refused as bad input, and kept when the block is interrupted
    (Ctrl-C, SIGTERM) or fails otherwise."""
    if path is None:
        yield None, None
        return
    digest = hashlib.sha256(json.dumps(list(frames)).encode()).hexdigest()
    journal = ShardJournal(path, {"ensemble": ensemble.fingerprint(), "frames": digest,
                                  "record_timing": record_timing})
    try:
        with detections_output(path) as writer:
            yield writer, journal
    except InputError:
        journal.remove()   # the run went through and its result was refused: nothing to resume
        raise
    journal.remove()


def detect_shard(ensemble: Ensemble, shard: tuple[Iterable[Frame], bool, bool]) -> DetectedShard:
    """:func:`detect_frames` over one shard (its frames, whether lines record the ensemble's time,
    and whether the frames keep their pixels), on whichever worker runs it."""
    frames, record_timing, keep_images = shard
    started = time.perf_counter()
    lines = _Lines()
    detected = [done if keep_images else replace(done, frame=replace(done.frame, image=None))
                for done in detect_frames(ensemble, frames, writer=lines, record_timing=record_timing)]
    return DetectedShard(detected, lines.records, worker_name(), time.perf_counter() - started)


def detect_shards(ensemble: Ensemble, shards: Sequence[DatasetFrames | ImageFiles], executor: Executor, *,
                  writer: JsonlWriter | None = None, progress: bool = False, throughput: Throughput | None = None,
                  record_timing: bool = False, journal: ShardJournal | None = None,
                  keep_images: bool = False) -> Iterator[DetectedFrame]:
    """The frames of every shard through the ensemble on ``executor``'s workers, which get the
    ensemble (its model bytes) once, given back and their lines written in shard order: a shard
    that finishes early waits for those before it, so ``detections.jsonl`` and every result built
    from the frames are the in-process ones. The frames come back without their pixels, which
    would cost a transfer each, but for ``keep_images`` on the local backend (free there: the
    caller that draws them need not read them again), and never from the journal. Each worker
    runs as many members at once as it has cores (``executor.cores_per_worker``). ``throughput``
    gets each shard's frames and seconds by worker. One progress bar counts frames over all
    shards. ``journal`` gets each shard as it comes back, and the shards it already holds are not
    run again."""
    keep_images = keep_images and executor.backend == "local"
    waiting = {} if journal is None else journal.finished(shards)
    todo = [index for index in range(len(shards)) if index not in waiting]
    next_shard = 0

    def in_order() -> Iterator[DetectedFrame]:
        nonlocal next_shard
        while next_shard in waiting:
            shard = waiting.pop(next_shard)
            next_shard += 1
            for line in shard.lines:
                if writer is not None:
                    writer.write(line)
            yield from shard.detected

    with tqdm(total=sum(map(len, shards)), initial=sum(len(s.detected) for s in waiting.values()),
              desc=f"detect ({executor.backend})", unit="frame", disable=not progress) as bar, \
            ensemble.with_pool(executor.cores_per_worker) as shared:
        yield from in_order()
        items = [(shards[index], record_timing, keep_images) for index in todo]
        for item, outcome in executor.map(detect_shard, items, shared=shared):
            index = todo[item]
            if isinstance(outcome, TaskError):
                raise RuntimeError(f"shard {index} of {len(shards)}: {outcome}\n{outcome.traceback}")
            bar.update(len(outcome.detected))
            if throughput is not None:
                throughput.record(outcome.worker, len(outcome.detected), outcome.seconds)
            if journal is not None:
                journal.record(index, outcome)
            waiting[index] = outcome
            yield from in_order()


def dataset_frame_keys(ground_truth: GroundTruth) -> list[tuple[str, int, int]]:
    """What identifies each frame of a dataset to a :class:`ShardJournal`: its image and size."""
    return [(frame.source, frame.width, frame.height) for frame in ground_truth.frames]


def detect_dataset_frames(ensemble: Ensemble, ground_truth: GroundTruth, *, executor: Executor | None = None,
                          writer: JsonlWriter | None = None, progress: bool = False,
                          throughput: Throughput | None = None,
                          journal: ShardJournal | None = None) -> Iterator[DetectedFrame]:
    """Every frame of the dataset through the ensemble, in the dataset's order, each line written
    to ``writer`` in that order: in this process, frame by frame (no ``executor``), or in shards
    of :data:`SHARD_FRAMES` on ``executor``'s workers (:func:`detect_shards`, which resumes from
    ``journal``)."""
    if executor is None:
        started, count = time.perf_counter(), 0
        for done in detect_frames(ensemble, DatasetFrames(ground_truth), writer=writer, progress=progress):
            count += 1
            yield done
        if throughput is not None:
            throughput.record(worker_name(), count, time.perf_counter() - started)
        return
    total = len(ground_truth.frames)
    yield from detect_shards(ensemble, [DatasetFrames(ground_truth, range(start, min(start + SHARD_FRAMES, total)))
                                        for start in range(0, total, SHARD_FRAMES)],
                             executor, writer=writer, progress=progress, throughput=throughput, journal=journal)


def _annotated_path(out: Path, source_root: Path, image_path: str) -> Path:
    # Relative to the folder as listed, not resolved: a symlink to a file elsewhere keeps its place.
    rel = Path(image_path).relative_to(source_root) if source_root.is_dir() else Path(Path(image_path).name)
    return out / "annotated" / rel.with_suffix(".jpg")


def _write_jpeg(path: Path, picture) -> None:
    """Encoded here and written by Python: any file name works, bytes that are not UTF-8 included."""
    ok, encoded = cv2.imencode(".jpg", picture)
    if not ok:
        raise InputError("cannot encode the annotated frame as JPEG", source=str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encoded.tobytes())


def run_detect(ensemble: Ensemble, source: str | Path, out: str | Path, *, render: bool = True,
               progress: bool = True, executor: Executor | None = None,
               throughput: Throughput | None = None) -> dict:
    """Process every frame; in a folder a frame that fails is recorded in the JSONL and skipped.
    With ``executor`` a folder's images go in shards to its workers (:func:`detect_shards`; an
    interrupted run's finished shards, kept beside ``detections.jsonl``, are taken as they are)
    and the annotated images are drawn here; a video or a lone image is one stream, run here."""
    frames = FrameSource(source)
    if executor is not None and executor.backend != "local" and frames.kind != "folder":
        raise InputError(f"--backend {executor.backend} spreads a folder's images over workers; "
                         f"a {frames.kind} runs in this process (--backend local)", source=str(source))
    out = prepare_out_dir(out)
    summary = {"source": str(source), "frames": 0, "objects": 0, "errors": [], "members": len(ensemble),
               "class_names": list(ensemble.class_names)}
    started = time.perf_counter()
    sharded = executor is not None and frames.kind == "folder"
    with contextlib.ExitStack() as outputs:   # each file put in place only when the whole job succeeded
        if sharded:
            writer, journal = outputs.enter_context(resumable_detections(
                out / "detections.jsonl", ensemble, [str(p) for p in frames.images], record_timing=True))
        else:
            writer = outputs.enter_context(detections_output(out / "detections.jsonl"))
        video = None
        if render and frames.kind == "video":
            video = VideoWriter(outputs.enter_context(atomic_output(out / "annotated.mp4")),
                                getattr(frames, "fps", 30.0))
            outputs.callback(video.close)
        bar = progress and len(frames) > 1
        if not sharded:
            stream = detect_frames(ensemble, frames, writer=writer, progress=bar,
                                   skip_failures=frames.kind == "folder", record_timing=True)
        else:
            stream = detect_shards(ensemble, [ImageFiles(frames.images[start:start + SHARD_FRAMES], start)
                                              for start in range(0, len(frames), SHARD_FRAMES)],
                                   executor, writer=writer, progress=bar, throughput=throughput,
                                   record_timing=True, journal=journal, keep_images=render)
        for done in stream:
            if done.error is not None:
                summary["errors"].append({"source": done.source, "frame": done.index, "error": done.error})
                continue
            summary["frames"] += 1
            summary["objects"] += len(done.objects)
            if render:
                # A shard run elsewhere, or taken from the journal, comes back without its pixels.
                image = done.frame.image if done.frame.image is not None else read_image(done.source)
                picture = draw_objects(image, done.objects)
                if video is not None:
                    video.write(picture)
                else:
                    _write_jpeg(_annotated_path(out, frames.path, done.source), picture)
        require_some_frame(summary["frames"], summary["errors"], str(source))
    summary["seconds"] = round(time.perf_counter() - started, 3)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


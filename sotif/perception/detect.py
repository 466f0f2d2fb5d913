"""The frame loop every batch job shares (frames → ensemble objects → JSONL), and ``sotif detect``.

:func:`detect_frames` is the one place that runs the ensemble over a sequence of frames, records a
frame that failed and writes ``detections.jsonl``; ``sotif detect`` (:func:`run_detect`), ``sotif
evaluate`` and ``sotif ensemble evaluate`` all iterate it. :func:`detect_dataset_frames` runs it
over a labelled dataset in shards on any backend of :mod:`sotif.parallel` and gives the frames
back in the dataset's order, so what a command writes does not depend on where they ran.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterable, Iterator, Sequence, Sized
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
from tqdm import tqdm

from sotif.data.datasets import GroundTruth
from sotif.data.records import JsonlWriter, error_record, frame_record
from sotif.data.sources import Frame, FrameSource, read_image
from sotif.errors import InputError
from sotif.outputs import atomic_output, prepare_out_dir, write_text_atomic
from sotif.parallel import Executor, TaskError, Throughput, worker_name
from sotif.perception.ensemble import Ensemble
from sotif.perception.render import VideoWriter, draw_objects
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

    def __iter__(self) -> Iterator[Frame]:
        for index, path in enumerate(self.paths, self.first):
            try:
                yield Frame(path, index, read_image(path))
            except InputError as exc:
                yield Frame(path, index, None, str(exc))


def detect_shard(ensemble: Ensemble, shard: tuple[Iterable[Frame], bool]) -> DetectedShard:
    """:func:`detect_frames` over one shard (its frames, and whether lines record the ensemble's
    time), on whichever worker runs it."""
    frames, record_timing = shard
    started = time.perf_counter()
    lines = _Lines()
    detected = [replace(done, frame=replace(done.frame, image=None))
                for done in detect_frames(ensemble, frames, writer=lines, record_timing=record_timing)]
    return DetectedShard(detected, lines.records, worker_name(), time.perf_counter() - started)


def detect_shards(ensemble: Ensemble, shards: Sequence[Iterable[Frame] | Sized], executor: Executor, *,
                  writer: JsonlWriter | None = None, progress: bool = False, throughput: Throughput | None = None,
                  record_timing: bool = False) -> Iterator[DetectedFrame]:
    """The frames of every shard through the ensemble on ``executor``'s workers, which get the
    ensemble (its model bytes) once, given back (without their pixels) and their lines written in
    shard order: a shard that finishes early waits for those before it, so ``detections.jsonl`` and
    every result built from the frames are the in-process ones. Each worker runs as many members
    at once as it has cores (``executor.cores_per_worker``). ``throughput`` gets each shard's
    frames and seconds by worker. One progress bar counts frames over all shards."""
    waiting: dict[int, DetectedShard] = {}
    next_shard = 0
    items = [(shard, record_timing) for shard in shards]
    with tqdm(total=sum(map(len, shards)), desc=f"detect ({executor.backend})", unit="frame",
              disable=not progress) as bar, ensemble.with_pool(executor.cores_per_worker) as shared:
        for index, outcome in executor.map(detect_shard, items, shared=shared):
            if isinstance(outcome, TaskError):
                raise RuntimeError(f"shard {index} of {len(shards)}: {outcome}\n{outcome.traceback}")
            bar.update(len(outcome.detected))
            if throughput is not None:
                throughput.record(outcome.worker, len(outcome.detected), outcome.seconds)
            waiting[index] = outcome
            while next_shard in waiting:
                shard = waiting.pop(next_shard)
                next_shard += 1
                for line in shard.lines:
                    if writer is not None:
                        writer.write(line)
                yield from shard.detected


def detect_dataset_frames(ensemble: Ensemble, ground_truth: GroundTruth, *, executor: Executor | None = None,
                          writer: JsonlWriter | None = None, progress: bool = False,
                          throughput: Throughput | None = None) -> Iterator[DetectedFrame]:
    """Every frame of the dataset through the ensemble, in the dataset's order, each line written
    to ``writer`` in that order: in this process (no ``executor``), or in shards of
    :data:`SHARD_FRAMES` on ``executor``'s workers (:func:`detect_shards`)."""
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
                             executor, writer=writer, progress=progress, throughput=throughput)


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
    With ``executor`` a folder's images go in shards to its workers (:func:`detect_shards`) and
    the annotated images are drawn here; a video or a lone image is one stream, run here."""
    frames = FrameSource(source)
    if executor is not None and frames.kind != "folder":
        raise InputError(f"--backend {executor.backend} spreads a folder's images over workers; "
                         f"a {frames.kind} runs in this process (--backend local)", source=str(source))
    out = prepare_out_dir(out)
    summary = {"source": str(source), "frames": 0, "objects": 0, "errors": [], "members": len(ensemble),
               "class_names": list(ensemble.class_names)}
    started = time.perf_counter()
    with contextlib.ExitStack() as outputs:   # each file put in place only when the whole job succeeded
        writer = outputs.enter_context(detections_output(out / "detections.jsonl"))
        video = None
        if render and frames.kind == "video":
            video = VideoWriter(outputs.enter_context(atomic_output(out / "annotated.mp4")),
                                getattr(frames, "fps", 30.0))
            outputs.callback(video.close)
        if executor is None:
            stream = detect_frames(ensemble, frames, writer=writer, progress=progress and len(frames) > 1,
                                   skip_failures=frames.kind == "folder", record_timing=True)
        else:
            stream = detect_shards(ensemble, [ImageFiles(frames.images[start:start + SHARD_FRAMES], start)
                                              for start in range(0, len(frames), SHARD_FRAMES)],
                                   executor, writer=writer, progress=progress, throughput=throughput,
                                   record_timing=True)
        for done in stream:
            if done.error is not None:
                summary["errors"].append({"source": done.source, "frame": done.index, "error": done.error})
                continue
            summary["frames"] += 1
            summary["objects"] += len(done.objects)
            if render:
                # Shards come back without their pixels: the driver reads the image again to draw it.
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


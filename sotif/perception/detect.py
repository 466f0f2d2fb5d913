"""The frame loop every batch job shares (frames → ensemble objects → JSONL), and ``sotif detect``.

:func:`detect_frames` is the one place that runs the ensemble over a sequence of frames, records a
frame that failed and writes ``detections.jsonl``; ``sotif detect`` (:func:`run_detect`), ``sotif
evaluate`` and ``sotif ensemble evaluate`` all iterate it.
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
        self.frames = ground_truth.frames
        self.indices = range(len(self.frames)) if indices is None else sorted(indices)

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
               progress: bool = True) -> dict:
    """Process every frame; in a folder a frame that fails is recorded in the JSONL and skipped."""
    frames = FrameSource(source)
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
        for done in detect_frames(ensemble, frames, writer=writer, progress=progress and len(frames) > 1,
                                  skip_failures=frames.kind == "folder", record_timing=True):
            if done.error is not None:
                summary["errors"].append({"source": done.source, "frame": done.index, "error": done.error})
                continue
            summary["frames"] += 1
            summary["objects"] += len(done.objects)
            if render:
                picture = draw_objects(done.frame.image, done.objects)
                if video is not None:
                    video.write(picture)
                else:
                    _write_jpeg(_annotated_path(out, frames.path, done.source), picture)
        require_some_frame(summary["frames"], summary["errors"], str(source))
    summary["seconds"] = round(time.perf_counter() - started, 3)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


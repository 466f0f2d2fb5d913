"""The batch detection job behind ``sotif detect``: frames → ensemble objects → JSONL + pictures."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
from tqdm import tqdm

from sotif.errors import InputError
from sotif.outputs import prepare_out_dir
from sotif.perception.ensemble import Ensemble
from sotif.data.records import JsonlWriter, error_record, frame_record
from sotif.perception.render import VideoWriter, draw_objects
from sotif.data.sources import FrameSource


def _annotated_path(out: Path, source_root: Path, image_path: str) -> Path:
    rel = Path(image_path).resolve().relative_to(source_root.resolve()) if source_root.is_dir() \
        else Path(Path(image_path).name)
    return out / "annotated" / rel.with_suffix(".jpg")


def run_detect(ensemble: Ensemble, source: str | Path, out: str | Path, *, render: bool = True,
               progress: bool = True) -> dict:
    """Process every frame; a frame that fails is recorded in the JSONL and skipped."""
    frames = FrameSource(source)
    out = prepare_out_dir(out)
    summary = {"source": str(source), "frames": 0, "objects": 0, "errors": [], "members": len(ensemble),
               "class_names": list(ensemble.class_names)}
    video = VideoWriter(out / "annotated.mp4", getattr(frames, "fps", 30.0)) if render and frames.kind == "video" else None
    started = time.perf_counter()
    try:
        with JsonlWriter(out / "detections.jsonl") as writer:
            bar = tqdm(frames, total=len(frames) or None, desc="detect", unit="frame",
                       disable=not progress or len(frames) <= 1)
            for frame in bar:
                if frame.error is not None:
                    writer.write(error_record(frame.source, frame.index, frame.error))
                    summary["errors"].append({"source": frame.source, "frame": frame.index, "error": frame.error})
                    continue
                try:
                    t0 = time.perf_counter()
                    objects = ensemble(frame.image)
                    elapsed_ms = (time.perf_counter() - t0) * 1e3
                except InputError as exc:
                    if frames.kind != "folder":
                        raise
                    writer.write(error_record(frame.source, frame.index, str(exc)))
                    summary["errors"].append({"source": frame.source, "frame": frame.index, "error": str(exc)})
                    continue
                h, w = frame.image.shape[:2]
                writer.write(frame_record(frame.source, frame.index, w, h, objects,
                                          ensemble_ms=round(elapsed_ms, 3)))
                summary["frames"] += 1
                summary["objects"] += len(objects)
                if render:
                    picture = draw_objects(frame.image, objects)
                    if video is not None:
                        video.write(picture)
                    else:
                        path = _annotated_path(out, frames.path, frame.source)
                        path.parent.mkdir(parents=True, exist_ok=True)
                        cv2.imwrite(str(path), picture)
    finally:
        if video is not None:
            video.close()
    summary["seconds"] = round(time.perf_counter() - started, 3)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary

"""Synthetic datasets on disk, laid out like PeSOTIF so the same evaluation code reads both.

    OUT/classes.txt                                  the 11 PeSOTIF classes, one per line
    OUT/images/<category>/<n>.jpg                    e.g. Environment/Rain/Synthetic/17.jpg
    OUT/labels/<category>/<n>.txt                    class cx cy w h key (normalised)
    OUT/images/annotations.json                      the same objects as COCO (file names relative
                                                     to images/, so categories match the YOLO tree)
    OUT/generation.json                              parameters, counts per category, failed frames

A frame's category is its strongest trigger (``Environment/<Trigger>/Synthetic``); without a
trigger, ``Object/Posture/Synthetic`` if a person in a low posture is visible, else
``Normal/Synthetic``. Frame ``n`` depends only on (seed, n), so a split can be regenerated or
extended frame by frame.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sotif.errors import InputError
from sotif.outputs import prepare_out_dir
from sotif.synth.camera import Camera
from sotif.synth.labels import CocoWriter, ObjectLabel, write_classes, write_yolo
from sotif.synth.render import render_frame
from sotif.synth.scenes import SceneProfile, profile as get_profile, sample_scene, sample_triggers
from sotif.synth.triggers import Trigger
from sotif.synth.world import Scene

SUFFIX = "Synthetic"
_COCO_EVERY = 200  # frames between rewrites of the COCO json (a killed run keeps most of it)


@dataclass
class SyntheticFrame:
    image: np.ndarray
    labels: list[ObjectLabel]
    triggers: list[Trigger]
    scene: Scene

    @property
    def category(self) -> str:
        if self.triggers:
            strongest = max(self.triggers, key=lambda t: t.severity)
            return f"Environment/{strongest.folder}/{SUFFIX}"
        if any(lab.posture in ("bending", "squatting", "sitting") for lab in self.labels):
            return f"Object/Posture/{SUFFIX}"
        return f"Normal/{SUFFIX}"


def frame_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(index)])


def sample_frame(camera: Camera, prof: SceneProfile, rng: np.random.Generator,
                 triggers: Sequence[tuple[str, float | None]] | None = None) -> SyntheticFrame:
    """One random scene rendered through ``camera``."""
    scene = sample_scene(rng, prof)
    trig = sample_triggers(rng, prof, triggers)
    image, labels = render_frame(camera, scene.ego, scene.actors, trig, seed=scene.seed, road=scene.road)
    return SyntheticFrame(image, labels, trig, scene)


def parse_size(text: str) -> tuple[int, int]:
    """``"640x384"`` → (640, 384)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"image size must look like 640x384, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise InputError(f"image size {w}x{h} is outside 16..8192 pixels")
    return w, h


def generate_dataset(out: str | Path, n: int, seed: int, *, profile: str = "test",
                     triggers: Sequence[tuple[str, float | None]] | None = None,
                     size: tuple[int, int] = (640, 384), camera: Camera | None = None,
                     jpeg_quality: int = 92,
                     progress: Callable[[int, int], None] | None = None) -> dict:
    """Render ``n`` frames into ``out`` (see the module doc for the layout); returns the summary."""
    if not isinstance(n, int) or n < 1:
        raise InputError(f"number of frames must be at least 1, got {n}")
    prof = get_profile(profile)
    out = prepare_out_dir(out, require_empty=True)
    camera = (camera or Camera()).scaled(*size)
    info = {"generator": "sotif.synth", "seed": seed, "profile": profile, "size": list(size),
            "triggers": [list(t) for t in triggers] if triggers else None,
            "camera": {"focal": camera.focal, "mount_height": camera.mount_height, "pitch": camera.pitch}}
    write_classes(out / "classes.txt")
    (out / "images").mkdir()
    coco = CocoWriter(out / "images" / "annotations.json", info)
    counts: dict[str, int] = {}
    failed: list[dict] = []
    started = time.perf_counter()
    for i in range(n):
        try:
            frame = sample_frame(camera, prof, frame_rng(seed, i), triggers)
            rel = f"{frame.category}/{i}.jpg"
            image_path = out / "images" / rel
            label_path = (out / "labels" / rel).with_suffix(".txt")
            image_path.parent.mkdir(parents=True, exist_ok=True)
            label_path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(image_path), frame.image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]):
                raise OSError(f"could not write {image_path}")
            write_yolo(label_path, frame.labels, *size)
        except (OSError, ValueError) as exc:  # record the frame and go on with the others
            failed.append({"frame": i, "error": f"{type(exc).__name__}: {exc}"})
            continue
        coco.add(rel, size[0], size[1], frame.labels,
                 triggers=[{"name": t.name, "severity": t.severity} for t in frame.triggers])
        counts[frame.category] = counts.get(frame.category, 0) + 1
        if (i + 1) % _COCO_EVERY == 0:
            coco.save()
        if progress is not None:
            progress(i + 1, n)
    coco.save()
    summary = {**info, "frames": n - len(failed), "objects": len(coco.annotations),
               "key_objects": sum(a["key"] for a in coco.annotations), "categories": dict(sorted(counts.items())),
               "failed": failed, "seconds": round(time.perf_counter() - started, 2)}
    (out / "generation.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary

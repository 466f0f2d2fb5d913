"""Annotated frames in the style of the paper's Fig. 10.

Each object gets its mean box and the two dashed 3σ boxes, and info lines (class and confidence,
members that detected it, entropy, uncertainty level), all coloured by level: white for low,
yellow for medium, red for high.
"""

from __future__ import annotations

import cv2
import numpy as np

from sotif.quantify.types import LEVEL_NAMES, EnsembleObjects, three_sigma_boxes

LEVEL_COLOURS_BGR = ((255, 255, 255), (0, 230, 255), (0, 0, 255))
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def dashed_rectangle(image: np.ndarray, box, colour, thickness: int = 1, dash: int = 6) -> None:
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    for (ax, ay), (bx, by) in (((x1, y1), (x2, y1)), ((x2, y1), (x2, y2)),
                               ((x2, y2), (x1, y2)), ((x1, y2), (x1, y1))):
        length = max(abs(bx - ax), abs(by - ay))
        for start in range(0, length, 2 * dash):
            end = min(start + dash, length)
            p = (ax + (bx - ax) * start // max(length, 1), ay + (by - ay) * start // max(length, 1))
            q = (ax + (bx - ax) * end // max(length, 1), ay + (by - ay) * end // max(length, 1))
            cv2.line(image, p, q, colour, thickness, cv2.LINE_AA)


def info_lines(objects: EnsembleObjects) -> list[list[str]]:
    """Each object's info lines (Fig. 10): its class and confidence, how many members detected it,
    E* and its level (the class vectors' winners found once for all objects)."""
    return [[f"{objects.class_name(label)} {confidence:.2f}", f"detected: {int(detected)}/{objects.members}",
             f"entropy: {entropy:.2f}", f"uncertain: {LEVEL_NAMES[int(level)]}"]
            for label, confidence, detected, entropy, level in zip(
                objects.labels.tolist(), objects.confidence.tolist(), objects.detected.tolist(),
                objects.penalized_entropy.tolist(), objects.level.tolist())]


def draw_objects(image: np.ndarray, objects: EnsembleObjects, *, scale: float | None = None) -> np.ndarray:
    """A copy of ``image`` with every object drawn; text size follows the image size."""
    canvas = image.copy()
    h, w = canvas.shape[:2]
    font_scale = scale if scale is not None else max(0.3, min(w, h) / 1400.0)
    thickness = max(1, int(round(font_scale * 2)))
    line_h = int(22 * font_scale) + 4
    inner, outer = three_sigma_boxes(objects.boxes, objects.box_std)
    info = info_lines(objects)
    # Draw the most uncertain last so a red warning is never hidden under a white box.
    for i in np.argsort(objects.penalized_entropy, kind="stable"):
        colour = LEVEL_COLOURS_BGR[int(objects.level[i])]
        x1, y1, x2, y2 = (int(round(v)) for v in objects.boxes[i])
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, thickness, cv2.LINE_AA)
        dashed_rectangle(canvas, outer[i], colour, 1)
        dashed_rectangle(canvas, inner[i], colour, 1)
        lines = info[i]
        top = y1 - line_h * len(lines)
        if top < 0:
            top = min(y2 + 2, h - line_h * len(lines))
        width_px = max(cv2.getTextSize(t, _FONT, font_scale, thickness)[0][0] for t in lines) + 6
        x0 = int(np.clip(x1, 0, max(0, w - width_px)))
        cv2.rectangle(canvas, (x0, max(top, 0)), (x0 + width_px, max(top, 0) + line_h * len(lines)), (0, 0, 0), -1)
        for k, text in enumerate(lines):
            y = max(top, 0) + line_h * (k + 1) - 4
            cv2.putText(canvas, text, (x0 + 3, y), _FONT, font_scale, colour, thickness, cv2.LINE_AA)
    return canvas


class VideoWriter:
    """An MP4 writer that opens on the first frame (the size is known only then)."""

    def __init__(self, path, fps: float = 30.0):
        self.path = str(path)
        self.fps = fps
        self._writer = None

    def write(self, frame: np.ndarray) -> None:
        if self._writer is None:
            h, w = frame.shape[:2]
            self._writer = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            self._size = (w, h)
        if (frame.shape[1], frame.shape[0]) != self._size:
            frame = cv2.resize(frame, self._size)
        self._writer.write(frame)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()

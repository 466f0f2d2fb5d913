"""Frame sources for batch jobs: one image, a folder of images (recursive), or a video file."""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sotif.data.limits import check_image_size
from sotif.errors import InputError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}


@dataclass
class Frame:
    source: str           # image path, or the video path
    index: int            # frame index within the source sequence
    image: np.ndarray | None
    error: str | None = None
    size: tuple[int, int] | None = None  # (width, height) a dataset labels it with; None: the image's


def read_image(path: str | Path) -> np.ndarray:
    """The image at ``path`` (BGR); its header's size is checked against the pixel limit before
    it is decoded, so a tiny file claiming a huge image allocates nothing."""
    path = Path(path)
    source = display_path(path)
    if not path.is_file():
        raise InputError("image not found", source=source)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"cannot read the image ({exc.strerror})", source=source) from None
    size = _header_size(data)
    if size is not None:
        check_image_size(*size, source=source)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise InputError("not a readable image (empty or corrupt)", source=source)
    return image


def _header_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) an image file's header states, read without decoding (None: PIL cannot tell)."""
    from PIL import Image

    own_bound = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None   # only the header is read here, and the limit is ours (check_image_size)
    try:
        with Image.open(io.BytesIO(data.tobytes())) as im:
            return im.size
    except Exception:  # noqa: BLE001 - PIL raises many types on a header it cannot parse; OpenCV decides
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = own_bound


def display_path(path: str | Path) -> str:
    """A path as messages show it: bytes of the name that are not UTF-8 as ``\\xNN``, never a crash."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


@contextlib.contextmanager
def _quiet_native_stderr():
    """FFmpeg inside OpenCV logs demuxer errors straight to fd 2; the caller reports them itself."""
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class FrameSource:
    """Iterates frames; in a folder a corrupt image is yielded with ``error`` set, not raised."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise InputError("source not found", source=str(self.path))
        self.kind: str
        if self.path.is_dir():
            self.kind = "folder"
            self.images = sorted(p for p in self.path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.images:
                raise InputError("folder holds no images", source=str(self.path))
            self.length: int | None = len(self.images)
        elif self.path.suffix.lower() in VIDEO_SUFFIXES:
            self.kind = "video"
            if display_path(self.path) != str(self.path):   # OpenCV crashes on such a name: refuse it
                raise InputError("OpenCV cannot open a video whose name is not UTF-8; rename the file",
                                 source=display_path(self.path))
            with _quiet_native_stderr():
                cap = cv2.VideoCapture(str(self.path))
                ok = cap.isOpened() and cap.read()[0]
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
            self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0
            cap.release()
            if not ok:
                raise InputError("not a readable video (no decodable frame)", source=str(self.path))
            self.length = count if count > 0 else None
        elif self.path.suffix.lower() in IMAGE_SUFFIXES:
            self.kind = "image"
            read_image(self.path)  # a lone bad image is the whole job's input: fail now
            self.length = 1
        else:
            raise InputError(f"unsupported source type {self.path.suffix!r} (image, folder or video)",
                             source=str(self.path))

    def __len__(self) -> int:
        return self.length or 0

    def __iter__(self) -> Iterator[Frame]:
        if self.kind == "video":
            cap = cv2.VideoCapture(str(self.path))
            index = 0
            try:
                while True:
                    ok, image = cap.read()
                    if not ok:
                        break
                    yield Frame(str(self.path), index, image)
                    index += 1
            finally:
                cap.release()
            return
        paths = self.images if self.kind == "folder" else [self.path]
        for index, p in enumerate(paths):
            try:
                yield Frame(str(p), index, read_image(p))
            except InputError as exc:
                yield Frame(str(p), index, None, str(exc))

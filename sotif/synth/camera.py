"""The forward camera: a pinhole at a fixed height over a flat road, pitched down a little.

The renderer projects world points with it, and the runtime loop inverts it for monocular
ranging: the bottom edge of a box touches the road, so its pixel row gives the range.

Coordinates are the vehicle's (ISO 8855): x ahead, y to the left, z up, in metres, with the origin
on the road under the camera. Image coordinates are pixels, u to the right and v down, with pixel
centres at integer + 0.5 (so the image spans [0, width] × [0, height]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from sotif.errors import InputError


@dataclass(frozen=True)
class Camera:
    """Pinhole camera ``mount_height`` metres above a flat road, pitched down by ``pitch`` radians.

    ``focal`` is in pixels of an image ``image_width`` × ``image_height``; the principal point is the
    image centre. :meth:`scaled` gives the same camera at another resolution.
    """

    image_width: int = 640
    image_height: int = 384
    focal: float = 686.0          # horizontal field of view ≈ 50° at 640 px
    mount_height: float = 1.5
    pitch: float = 0.03           # ≈ 1.7° down: the horizon sits a little above the image centre

    def __post_init__(self) -> None:
        if self.image_width <= 0 or self.image_height <= 0:
            raise InputError(f"image size must be positive, got {self.image_width}x{self.image_height}")
        if not self.focal > 0:
            raise InputError(f"focal length must be positive, got {self.focal}")
        if not self.mount_height > 0:
            raise InputError(f"camera height must be positive, got {self.mount_height}")
        if not -0.5 < self.pitch < 0.5:
            raise InputError(f"camera pitch {self.pitch} rad is outside (-0.5, 0.5)")

    @property
    def cx(self) -> float:
        return self.image_width / 2.0

    @property
    def cy(self) -> float:
        return self.image_height / 2.0

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, OpenCV's order."""
        return self.image_width, self.image_height

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera seen at another resolution (focal scales with the width)."""
        return replace(self, image_width=int(width), image_height=int(height),
                       focal=self.focal * width / self.image_width)

    @cached_property
    def rotation(self) -> np.ndarray:
        """Rows: the camera's right, down and forward axes in the vehicle frame."""
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        return np.array([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]])

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """Vehicle-frame points ``(..., 3)`` → camera frame ``(..., 3)``: right, down, forward."""
        p = np.asarray(points, dtype=np.float64) - (0.0, 0.0, self.mount_height)
        # One 2D product: numpy's stacked (..., n, 3) @ (3, 3) takes a slower loop, for the same values.
        return (p.reshape(-1, 3) @ self.rotation.T).reshape(p.shape)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle-frame points ``(..., 3)`` → pixels ``(..., 2)`` and depth along the optical axis.

        Points with depth ≤ 0 are behind the camera; their pixels are meaningless and the caller
        must clip them (see :func:`sotif.synth.render` for polygons).
        """
        cam = self.to_camera(points)
        depth = cam[..., 2]
        safe = np.where(depth > 1e-6, depth, 1e-6)
        uv = np.empty(cam.shape[:-1] + (2,))
        uv[..., 0] = self.cx + self.focal * cam[..., 0] / safe
        uv[..., 1] = self.cy + self.focal * cam[..., 1] / safe
        return uv, depth

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon (rows above it never meet the road)."""
        return self.cy - self.focal * math.tan(self.pitch)

    def ground_range(self, row) -> np.ndarray | float:
        """Range x (metres ahead) of the road point seen at image row ``row`` (pixels, may be fractional).

        The inverse of projecting ``(x, ·, 0)``: a box's bottom edge gives the range of the object's
        nearest ground contact. Rows at or above the horizon give ``inf``.
        """
        t = (np.asarray(row, dtype=np.float64) - self.cy) / self.focal
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        denom = t * c + s
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(denom > 1e-9, self.mount_height * (c - t * s) / np.where(denom > 1e-9, denom, 1.0), np.inf)
        return float(x) if np.ndim(x) == 0 else x

    def ground_point(self, u, v) -> tuple[np.ndarray | float, np.ndarray | float]:
        """(range x, lateral y) of the road point seen at pixel (u, v); inf/nan above the horizon."""
        x = np.asarray(self.ground_range(v), dtype=np.float64)
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        depth = x * c + self.mount_height * s
        with np.errstate(invalid="ignore"):
            y = np.where(np.isfinite(x), -(np.asarray(u, dtype=np.float64) - self.cx) * depth / self.focal, np.nan)
        if np.ndim(x) == 0:
            return float(x), float(y)
        return x, y

    def box_ground_position(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Monocular ranging of xyxy boxes ``(N, 4)``: (range, lateral) of each bottom-edge centre."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        x, y = self.ground_point((b[:, 0] + b[:, 2]) / 2.0, b[:, 3])
        return np.atleast_1d(x), np.atleast_1d(y)


def camera_for_fov(width: int, height: int, hfov_deg: float = 50.0, **kwargs) -> Camera:
    """A camera with the given horizontal field of view."""
    focal = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return Camera(image_width=width, image_height=height, focal=focal, **kwargs)

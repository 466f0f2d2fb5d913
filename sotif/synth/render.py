"""The procedural forward-camera renderer: one frame from a camera, an ego pose and actors.

Vehicles, buildings and traffic lights are 3D boxes whose visible faces are projected through the
pinhole camera; persons, cones and sign plates are drawn as silhouettes that exactly fill the
projection of their 3D extent, so every label box is the tight box of the drawn pixels and its
bottom edge is the object's ground contact. Painter's order (far to near) handles occlusion; an
id buffer drawn alongside gives each label its visible fraction and each pixel its depth (for fog).

Realism is secondary to *controllable* appearance: the sanitation worker's orange uniform with
light stripes and the traffic cone's orange body with white bands are deliberately alike, and the
lower the worker's posture, the more cone-like the silhouette.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from sotif.errors import InputError
from sotif.synth.camera import Camera
from sotif.synth.labels import ObjectLabel
from sotif.synth.triggers import KEY_DEGRADATION, LightSource, Trigger, apply_triggers, degradation
from sotif.synth.world import (
    CONE_SIZE,
    LIGHT_BOTTOM,
    LIGHT_HOUSING,
    POSTURE_FOOTPRINT,
    POSTURE_HEIGHT,
    SIGN_BOTTOM,
    SIGN_PLATE,
    VEHICLE_SIZE,
    Actor,
    EgoPose,
    Road,
)

_NEAR = 0.5            # near clipping plane (m of optical depth)
_SHIFT = 4             # sub-pixel bits for OpenCV drawing
_SKY_DEPTH = 1000.0
_MAX_ACTORS = 200      # ids 1..255 of the uint8 id buffer are shared by props and actors
MIN_VISIBLE = 0.15     # objects less visible than this (occluded/outside) get no label
KEY_VISIBLE = 0.6      # objects less visible than this are hard (key)

Colour = tuple[int, int, int]

VEHICLE_PAINT: tuple[Colour, ...] = (
    (235, 235, 235), (30, 30, 30), (128, 128, 128), (190, 190, 185), (40, 40, 170), (150, 70, 30),
    (40, 90, 40), (150, 180, 200), (90, 40, 80), (60, 60, 110),
)
BUS_PAINT: tuple[Colour, ...] = ((230, 230, 225), (170, 90, 30), (50, 50, 180), (60, 140, 60), (30, 200, 230))
SHIRTS: tuple[Colour, ...] = (
    (200, 60, 40), (40, 40, 40), (230, 230, 230), (60, 120, 40), (140, 60, 130), (60, 60, 200),
    (120, 170, 200), (90, 90, 90), (180, 130, 60), (50, 80, 120),
)
PANTS: tuple[Colour, ...] = ((60, 40, 30), (30, 30, 30), (110, 80, 50), (90, 90, 90), (150, 140, 130))
SKIN: tuple[Colour, ...] = ((150, 180, 225), (120, 150, 200), (80, 110, 160), (60, 80, 120))
HAIR: tuple[Colour, ...] = ((20, 20, 20), (30, 50, 80), (60, 90, 130), (140, 140, 140))
ORANGE: Colour = (25, 105, 245)            # sanitation uniform and cone body share this hue
REFLECTIVE: Colour = (215, 225, 225)
CONE_WHITE: Colour = (235, 235, 235)


@dataclass
class Backdrop:
    """The static surroundings of a scene: sky, asphalt tone and roadside props in world metres.

    A closed-loop scenario builds one and passes it with every frame so the world stays put while
    the ego moves; a dataset frame draws a fresh one per frame.
    """

    sky_top: Colour = (200, 150, 110)
    sky_horizon: Colour = (230, 215, 200)
    asphalt: Colour = (85, 85, 88)
    verge: Colour = (70, 110, 80)
    sidewalk: Colour = (150, 150, 150)
    buildings: list[tuple[float, float, float, float, float, Colour]] = field(default_factory=list)
    trees: list[tuple[float, float, float]] = field(default_factory=list)
    lamps: list[tuple[float, float]] = field(default_factory=list)
    dash_phase: float = 0.0

    @classmethod
    def random(cls, rng: np.random.Generator, road: Road, x_from: float, x_to: float, *,
               building_heights: tuple[float, float] = (5.0, 22.0), building_setback: float = 0.0) -> Backdrop:
        """Buildings, trees and street lamps along both sides of ``road`` from ``x_from`` to ``x_to``;
        building heights are drawn from ``building_heights`` (m) and their fronts stand
        ``building_setback`` m further from the road than a dataset frame's (the draws are the same
        either way, so a seed keeps its street)."""
        sky = int(rng.integers(0, 3))
        tops = ((205, 150, 105), (170, 170, 170), (215, 180, 140))
        horizons = ((235, 220, 205), (200, 200, 200), (230, 225, 215))
        edge = road.half_width + road.sidewalk
        buildings, trees, lamps = [], [], []
        for side in (-1.0, 1.0):
            x = x_from + rng.uniform(0, 15)
            while x < x_to:
                length = rng.uniform(8, 28)
                if rng.random() < 0.75:
                    depth = rng.uniform(6, 16)
                    near = edge + building_setback + rng.uniform(1.0, 8.0)
                    grey = int(rng.integers(90, 210))
                    tint = rng.integers(-25, 25, 3)
                    colour = tuple(min(max(int(grey + t), 40), 230) for t in tint)
                    buildings.append((x + length / 2, side * (near + depth / 2), length, depth,
                                      rng.uniform(*building_heights), colour))
                x += length + rng.uniform(1, 12)
            x = x_from + rng.uniform(0, 20)
            while x < x_to:
                if rng.random() < 0.5:
                    trees.append((x, side * (edge + rng.uniform(0.5, 2.5)), rng.uniform(3.0, 7.0)))
                x += rng.uniform(8, 25)
            x = x_from + rng.uniform(0, 30)
            while x < x_to:
                lamps.append((x, side * (edge - 0.4)))
                x += rng.uniform(25, 40)
        asphalt = int(rng.integers(70, 110))
        return cls(tops[sky], horizons[sky], (asphalt, asphalt, asphalt + 3),
                   tuple(int(c) for c in (rng.integers(50, 90), rng.integers(90, 130), rng.integers(60, 100))),
                   (int(rng.integers(130, 170)),) * 3, buildings, trees, lamps, float(rng.uniform(0, 9)))


class _Canvas:
    """Draws into the image and, with the same shapes, into an id buffer."""

    def __init__(self, camera: Camera):
        self.camera = camera
        w, h = camera.size
        self.image = np.empty((h, w, 3), np.uint8)   # the backdrop fills every pixel
        self.ids = np.zeros((h, w), np.uint8)
        self.cam_pos = np.array([0.0, 0.0, camera.mount_height])
        self.offset = self.cam_pos
        self.rotation_t = camera.rotation.T
        self.centre = np.array([camera.cx, camera.cy])

    def _pts(self, uv: np.ndarray) -> np.ndarray:
        # Camera pixels have centres at +0.5; OpenCV's at integers.
        return np.round((uv - 0.5) * (1 << _SHIFT)).astype(np.int32)

    def fill_pts(self, pts: np.ndarray | None, colour: Colour, ident: int, with_ids: bool = True) -> None:
        """A polygon in OpenCV's fixed-point pixels (None: nothing to draw)."""
        if pts is None:
            return
        cv2.fillPoly(self.image, [pts], colour, cv2.LINE_AA, _SHIFT)
        if with_ids:
            cv2.fillPoly(self.ids, [pts], ident, cv2.LINE_8, _SHIFT)

    def fill_ids(self, contours: list[np.ndarray], ident: int) -> None:
        """Non-overlapping polygons (e.g. the faces of one box) into the id buffer in one call: the
        same pixels as one call each, since every one sets the same ``ident``."""
        cv2.fillPoly(self.ids, contours, ident, cv2.LINE_8, _SHIFT)

    def fill_px(self, uv: np.ndarray, colour: Colour, ident: int) -> None:
        self.fill_pts(self._pts(np.asarray(uv, np.float64)), colour, ident)

    def ellipse_px(self, centre, axes, colour: Colour, ident: int | None) -> None:
        """A filled ellipse; with ``ident`` None it is left out of the id buffer."""
        scale = 1 << _SHIFT
        c = (int(round((float(centre[0]) - 0.5) * scale)), int(round((float(centre[1]) - 0.5) * scale)))
        a = (max(1, int(round(float(axes[0]) * scale))), max(1, int(round(float(axes[1]) * scale))))
        self.ellipse_fixed(c, a, colour, ident)

    def ellipse_fixed(self, centre: tuple[int, int], axes: tuple[int, int], colour: Colour, ident: int | None) -> None:
        """:meth:`ellipse_px` with centre and half-axes already in OpenCV's fixed-point pixels."""
        cv2.ellipse(self.image, centre, axes, 0, 0, 360, colour, -1, cv2.LINE_AA, _SHIFT)
        if ident is not None:
            cv2.ellipse(self.ids, centre, axes, 0, 0, 360, ident, -1, cv2.LINE_8, _SHIFT)

    def project_polys(self, polys: np.ndarray, *, with_uv: bool = False):
        """Planar polygons ``(K, n, 3)`` in the vehicle frame, clipped at the near plane: each one's
        vertices in OpenCV's fixed-point pixels (None for one wholly behind it), and with ``with_uv``
        before that the same in pixels. One array pass for those in front and one for those that
        cross it."""
        k, n = polys.shape[:2]
        # One 2D product: numpy's stacked (K, n, 3) @ (3, 3) takes a slower loop, for the same values.
        cam = ((polys.reshape(-1, 3) - self.offset) @ self.rotation_t).reshape(k, n, 3)
        behind = cam[..., 2].min(axis=-1) < _NEAR
        # Those behind are clipped below; the floor only keeps their first, discarded pixels finite.
        uv = cam[..., :2] * (self.camera.focal / np.maximum(cam[..., 2:3], _NEAR)) + self.centre
        uvs, pts = list(uv) if with_uv else None, list(self._pts(uv))
        crossing = np.flatnonzero(behind)
        if len(crossing):
            clipped, keep = _clip_near(cam[crossing])
            depth = np.where(keep[..., None], clipped[..., 2:3], 1.0)
            cuv = clipped[..., :2] * (self.camera.focal / depth) + self.centre
            cpts = self._pts(cuv)
            for j, c_uv, c_pts, m in zip(crossing.tolist(), cuv, cpts, keep):
                ok = m.sum() >= 3
                pts[j] = c_pts[m] if ok else None
                if with_uv:
                    uvs[j] = c_uv[m] if ok else None
        return (uvs, pts) if with_uv else pts


def _clip_near(cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sutherland–Hodgman against the plane depth = _NEAR (camera frame) for polygons ``(K, n, 3)``
    at once: every polygon's candidate vertices ``(K, 2n, 3)`` (each vertex, then where the edge
    from it crosses the plane) and which of them the clipped polygon keeps, in order."""
    k, n = cam.shape[:2]
    nxt = np.concatenate([cam[:, 1:], cam[:, :1]], axis=1)
    candidates = np.empty((k, n, 2, 3))
    keep = np.empty((k, n, 2), dtype=bool)
    inside = keep[..., 0] = cam[..., 2] >= _NEAR
    cross = keep[..., 1] = inside != (nxt[..., 2] >= _NEAR)
    t = np.where(cross, (_NEAR - cam[..., 2]) / np.where(cross, nxt[..., 2] - cam[..., 2], 1.0), 0.0)
    candidates[..., 0, :] = cam
    candidates[..., 1, :] = cam + t[..., None] * (nxt - cam)
    return candidates.reshape(k, 2 * n, 3), keep.reshape(k, 2 * n)


# ------------------------------------------------------------------------------- 3D boxes
_UNIT_FOOTPRINT = np.array([[-0.5, -0.5], [-0.5, 0.5], [0.5, 0.5], [0.5, -0.5]])


def _box_corners(cx, cy, heading, length, width, z0, z1) -> np.ndarray:
    """8 corners (vehicle frame): bottom rear-right, rear-left, front-left, front-right, then top.

    Scalars give one box ``(8, 3)``; arrays (broadcast together) give ``(..., 8, 3)``.
    """
    args = (cx, cy, heading, length, width, z0, z1)
    if all(isinstance(v, (float, int)) for v in args):   # one box (most calls): one array, the same values
        cx, cy, heading, length, width, z0, z1 = np.array(args, dtype=np.float64)[:, None]
    else:
        cx, cy, heading, length, width, z0, z1 = (np.asarray(v, dtype=np.float64)[..., None]
                                                  for v in np.broadcast_arrays(*args))
    return _footprint_corners(cx, cy, np.cos(heading), np.sin(heading), _UNIT_FOOTPRINT[:, 0] * length,
                              _UNIT_FOOTPRINT[:, 1] * width, z0, z1)


def _footprint_corners(cx, cy, c, s, lx, ly, z0, z1) -> np.ndarray:
    """:func:`_box_corners` from the boxes' centres ``(..., 1)``, heading cosines and sines and
    their footprints' corner offsets ``(..., 4)`` along and across them."""
    out = np.empty(lx.shape[:-1] + (8, 3))
    out[..., :4, 0] = out[..., 4:, 0] = cx + c * lx - s * ly
    out[..., :4, 1] = out[..., 4:, 1] = cy + s * lx + c * ly
    out[..., :4, 2] = z0
    out[..., 4:, 2] = z1
    return out


# Faces as corner indices: bottom-left, bottom-right, top-right, top-left seen from outside.
_FACES = {
    "rear": (1, 0, 4, 5), "front": (3, 2, 6, 7), "left": (2, 1, 5, 6), "right": (0, 3, 7, 4),
    "top": (4, 7, 6, 5),
}
_SHADE = {"rear": 1.0, "front": 1.0, "left": 0.82, "right": 0.82, "top": 1.12}


def _shade(colour: Colour, factor: float) -> Colour:
    return _shaded(tuple(colour), factor)


@functools.lru_cache(maxsize=1024)
def _shaded(colour: Colour, factor: float) -> Colour:
    return tuple(int(min(255, max(0, c * factor))) for c in colour)


def _sub_quad_weights(s0, s1, t0, t1) -> np.ndarray:
    """Weights ``(..., 4, 4)`` on a planar face's corners (bottom-left, bottom-right, top-right,
    top-left) that give the corners, in the same order, of its part between fractions s (along the
    bottom edge) and t (upwards): bilinear in (s, t). The fractions broadcast together; a face
    ``(..., 4, 3)`` times them is the part (one matrix product, where a frame draws many)."""
    s0, s1, t0, t1 = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (s0, s1, t0, t1)))
    s, t = np.stack([s0, s1, s1, s0], axis=-1), np.stack([t0, t0, t1, t1], axis=-1)
    return np.stack([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t], axis=-1)


_FACE_INDEX = np.array(list(_FACES.values()))
_FACE_NAMES = tuple(_FACES)


def _box_faces(corners: np.ndarray, cam_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces ``(..., 5, 4, 3)`` of boxes ``(..., 8, 3)`` in :data:`_FACES` order, and which of them
    face the camera ``(..., 5)``."""
    faces = corners[..., _FACE_INDEX, :]
    # sum / n is numpy's mean to the bit, without its per-call overhead (a few polygons per call)
    mids = faces.sum(axis=-2) / 4
    normals = mids - (corners.sum(axis=-2) / 8)[..., None, :]
    normals[..., 2] = 0.0
    normals[..., -1, :] = (0.0, 0.0, 1.0)           # the top face
    facing = np.einsum("...ij,...ij->...i", normals, cam_pos - mids) > 0
    return faces, facing


def _draw_box(canvas: _Canvas, corners: np.ndarray, colour: Colour, ident: int) -> None:
    """The box's faces that face the camera, shaded, projected in one pass."""
    faces, facing = _box_faces(corners, canvas.cam_pos)
    visible = np.flatnonzero(facing)
    if len(visible):
        for k, pts in zip(visible.tolist(), canvas.project_polys(faces[visible])):
            canvas.fill_pts(pts, _shade(colour, _SHADE[_FACE_NAMES[k]]), ident)


# ------------------------------------------------------------------------------- actors
@dataclass
class _Placed:
    """An actor in the vehicle frame with what the renderer needs to draw and label it."""

    actor: Actor
    index: int
    cx: float
    cy: float
    heading: float
    distance: float = 0.0
    corners: np.ndarray | None = None   # the 3D extent that bounds the label box
    box: np.ndarray | None = None       # its projection (xyxy pixels); None where it reaches behind the camera
    shadow: np.ndarray | None = None    # the ground shadow's polygon (OpenCV's fixed-point pixels)


def _vehicle_parts(cls: str) -> list[tuple[str, float, float, float, float, float, float]]:
    """(name, centre ahead, centre left, length, width, z0, z1) of each box part in drawing order,
    in the vehicle's own metres; the four wheels first."""
    length, width, height = VEHICLE_SIZE[cls]
    wl, ww, wh = (0.62, 0.22, 0.62) if cls == "car" else (1.0, 0.3, 1.0)
    wheels = [("wheels", fx * length, fy * (width / 2 - ww / 2), wl, ww, 0.0, wh)
              for fx in (-0.32, 0.32) for fy in (-1.0, 1.0)]
    if cls == "car":
        body = [("body", -length / 2, length / 2, 1.0, 0.25, 0.55 * height),
                ("cabin", -0.32 * length, 0.18 * length, 0.9, 0.55 * height, height)]
    elif cls == "bus":
        body = [("body", -length / 2, length / 2, 1.0, 0.35, height)]
    else:
        body = [("chassis", -length / 2, length / 2, 0.92, 0.5, 1.05),
                ("cargo", -length / 2, length / 2 - 2.4, 1.0, 1.0, height),
                ("cab", length / 2 - 2.2, length / 2, 1.0, 0.75, 0.88 * height)]
    return wheels + [(name, (lx0 + lx1) / 2, 0.0, lx1 - lx0, width * wf, z0, z1) for name, lx0, lx1, wf, z0, z1 in body]


_GLASS: Colour = (70, 55, 45)
_TAIL: Colour = (30, 30, 210)
_HEAD: Colour = (200, 240, 255)


@functools.cache
def _decorations(cls: str, part: str, face: str) -> tuple[tuple[float, float, float, float, Colour, float | None], ...]:
    """What is painted on a vehicle part's face, in order: (s0, s1, t0, t1, colour, light strength
    or None) with the fractions of :func:`_sub_quad_weights`; a strength makes it a lamp (a light source)."""
    out = []
    if part in ("body", "chassis"):
        if face == "rear":
            out += [(0.03, 0.18, 0.55, 0.85, _TAIL, 0.6), (0.82, 0.97, 0.55, 0.85, _TAIL, 0.6),
                    (0.4, 0.6, 0.3, 0.55, (210, 210, 210), None)]
        elif face == "front":
            out += [(0.3, 0.7, 0.35, 0.7, (40, 40, 40), None), (0.04, 0.22, 0.55, 0.8, _HEAD, 1.0),
                    (0.78, 0.96, 0.55, 0.8, _HEAD, 1.0)]
    if part == "body" and cls == "bus" and face != "top":
        band = (0.05, 0.95, 0.5, 0.88) if face in ("left", "right", "front") else (0.15, 0.85, 0.62, 0.9)
        out.append((*band, _GLASS, None))
        if face == "rear":
            out += [(0.04, 0.18, 0.08, 0.2, _TAIL, 0.6), (0.82, 0.96, 0.08, 0.2, _TAIL, 0.6)]
        elif face == "front":
            out += [(0.05, 0.2, 0.05, 0.14, _HEAD, 1.0), (0.8, 0.95, 0.05, 0.14, _HEAD, 1.0)]
    if part == "cabin" and face != "top":
        out.append((0.08, 0.92, 0.12, 0.9, _GLASS, None))
    elif part == "cab" and face in ("front", "left", "right"):
        out.append((0.08, 0.92, 0.5, 0.9, _GLASS, None))
    return tuple(out)


@dataclass(frozen=True)
class _VehicleModel:
    """A vehicle class's polygons in its own frame (x ahead, y left from its footprint centre), in
    drawing order: every part's faces in :data:`_FACES` order, each followed by its decorations.

    ``owner`` is the face (part × 5 + face) whose facing the camera decides whether a polygon is
    drawn; ``mids`` and ``normals`` ``(parts × 5, 3)`` make that test; ``part`` is its part's index.
    A polygon's colour is its ``fixed`` colour, or for a face its part's paint (``role``) shaded by
    ``shade``; ``strength`` makes it a lamp."""

    polys: np.ndarray
    owner: np.ndarray
    mids: np.ndarray
    normals: np.ndarray
    part: tuple[int, ...]
    role: tuple[str, ...]
    shade: tuple[float, ...]
    fixed: tuple[Colour | None, ...]
    strength: tuple[float | None, ...]


@functools.cache
def _vehicle_model(cls: str) -> _VehicleModel:
    names, lx, ly, length, width, z0, z1 = zip(*_vehicle_parts(cls))
    corners = _box_corners(np.array(lx), np.array(ly), 0.0, length, width, z0, z1)
    faces = corners[:, _FACE_INDEX, :]                                    # (P, 5, 4, 3)
    mids = faces.sum(axis=-2) / 4
    normals = mids - (corners.sum(axis=-2) / 8)[:, None, :]
    normals[..., 2] = 0.0
    normals[:, -1, :] = (0.0, 0.0, 1.0)                                   # the top face
    polys, owner, role, shade, fixed, strength = [], [], [], [], [], []
    for i, part in enumerate(names):
        for f, face in enumerate(_FACE_NAMES):
            polys.append(faces[i, f])
            owner.append(i * 5 + f)
            role.append(part)
            shade.append(_SHADE[face])
            fixed.append(None)
            strength.append(None)
            for s0, s1, t0, t1, deco, lamp in _decorations(cls, part, face):
                polys.append(_sub_quad_weights(s0, s1, t0, t1) @ faces[i, f])
                owner.append(i * 5 + f)
                role.append(part)
                shade.append(1.0)
                fixed.append(deco)
                strength.append(lamp)
    for array in (polys := np.array(polys), owner := np.array(owner), mids := mids.reshape(-1, 3),
                  normals := normals.reshape(-1, 3)):
        array.flags.writeable = False
    return _VehicleModel(polys, owner, mids, normals, tuple((owner // 5).tolist()), tuple(role), tuple(shade),
                         tuple(fixed), tuple(strength))


@functools.lru_cache(maxsize=1024)
def _vehicle_colours(cls: str, paint: Colour, cab_paint: Colour) -> tuple[Colour, ...]:
    """The colour of every polygon of :func:`_vehicle_model` for a vehicle painted ``paint`` with a
    ``cab_paint`` cab (a few hundred combinations: kept)."""
    model = _vehicle_model(cls)
    paints = {"wheels": (25, 25, 25), "cab": cab_paint, "chassis": (50, 50, 50)}
    return tuple(fixed or _shade(paints.get(role, paint), shade)
                 for role, shade, fixed in zip(model.role, model.shade, model.fixed))


def _draw_vehicle(canvas: _Canvas, p: _Placed, ident: int, rng: np.random.Generator,
                  lights: list[LightSource]) -> None:
    """The vehicle's parts far face first within each part, every face followed by its decorations;
    the faces that face the camera picked in the vehicle's own frame, placed and projected in one pass.
    The id buffer gets each part's faces in one call (its decorations lie on them)."""
    a = p.actor
    palette = BUS_PAINT if a.cls == "bus" else VEHICLE_PAINT
    paint = a.colour or palette[int(rng.integers(0, len(palette)))]
    cab_paint = VEHICLE_PAINT[int(rng.integers(0, 10))]
    colours = _vehicle_colours(a.cls, tuple(paint), cab_paint)
    model = _vehicle_model(a.cls)
    c, s = math.cos(p.heading), math.sin(p.heading)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    where = np.array([p.cx, p.cy, 0.0])
    camera = (canvas.cam_pos - where) @ rotation                         # in the vehicle's own frame
    facing = np.einsum("ij,ij->i", model.normals, camera - model.mids) > 0
    drawn = np.flatnonzero(facing[model.owner])
    placed = (model.polys[drawn].reshape(-1, 3) @ rotation.T + where).reshape(-1, 4, 3)
    uvs, pts = canvas.project_polys(placed, with_uv=True)
    faces: dict[int, list[np.ndarray]] = {}
    for k, uv, q in zip(drawn.tolist(), uvs, pts):
        colour = colours[k]
        canvas.fill_pts(q, colour, ident, with_ids=False)
        if model.fixed[k] is None and q is not None:
            faces.setdefault(model.part[k], []).append(q)
        strength = model.strength[k]
        if strength is not None and uv is not None:
            centre = uv.sum(axis=0) / len(uv)
            lights.append(LightSource(float(centre[0]), float(centre[1]),
                                      float(max(1.0, (uv[:, 0].max() - uv[:, 0].min()) / 2)), colour, strength))
    for contours in faces.values():
        canvas.fill_ids(contours, ident)


def _person_look(a: Actor, rng: np.random.Generator) -> dict[str, Colour]:
    skin = SKIN[int(rng.integers(0, len(SKIN)))]
    if a.look == "sanitation":
        jitter = rng.integers(-12, 12, 3)
        orange = tuple(min(255, max(0, c + j)) for c, j in zip(ORANGE, jitter.tolist()))
        # A cap (orange or yellow) on some workers, bare hair on the others: a dark head on an orange
        # body is the one cue that tells a low worker from a cone.
        pick = rng.random()
        head = orange if pick < 0.3 else (40, 200, 230) if pick < 0.45 else HAIR[int(rng.integers(0, len(HAIR)))]
        return {"top": orange, "pants": orange, "skin": skin, "hair": head, "shoe": (30, 30, 30),
                "stripe": REFLECTIVE}
    shirt = a.colour or SHIRTS[int(rng.integers(0, len(SHIRTS)))]
    return {"top": shirt, "pants": PANTS[int(rng.integers(0, len(PANTS)))], "skin": skin,
            "hair": HAIR[int(rng.integers(0, len(HAIR)))], "shoe": (30, 30, 30), "stripe": None}


def _band(quad, v0: float, v1: float):
    """The slice v ∈ [v0, v1] of a quad given as top-left, top-right, bottom-right, bottom-left."""
    (tlu, tlv), (tru, trv), (bru, brv), (blu, blv) = quad
    def left(v):
        t = (v - tlv) / (blv - tlv)
        return tlu + t * (blu - tlu)
    def right(v):
        t = (v - trv) / (brv - trv)
        return tru + t * (bru - tru)
    return [(left(v0), v0), (right(v0), v0), (right(v1), v1), (left(v1), v1)]


def _mirror(quad):
    return [(1.0 - u, v) for u, v in quad]


# Silhouettes in box-normalised coordinates (u across, v down, both in [0, 1]); each posture's
# parts together touch all four edges so the label box is tight. ("kind", geometry, colour key,
# stripe bands in v for striped uniforms).
_TORSO_UP = [(0.18, 0.17), (0.82, 0.17), (0.76, 0.55), (0.24, 0.55)]
_LEG_UP = [(0.27, 0.52), (0.48, 0.52), (0.47, 0.96), (0.31, 0.96)]
_ARM_UP = [(0.07, 0.18), (0.2, 0.17), (0.15, 0.5), (0.0, 0.49)]
_UPRIGHT_BODY = [
    ("poly", _LEG_UP, "pants", (0.76, 0.81)), ("poly", _mirror(_LEG_UP), "pants", (0.76, 0.81)),
    ("poly", [(0.25, 0.95), (0.48, 0.95), (0.48, 1.0), (0.24, 1.0)], "shoe", None),
    ("poly", [(0.52, 0.95), (0.75, 0.95), (0.76, 1.0), (0.52, 1.0)], "shoe", None),
    ("poly", _ARM_UP, "top", (0.33, 0.37)), ("poly", _mirror(_ARM_UP), "top", (0.33, 0.37)),
    ("ellipse", (0.08, 0.51, 0.07, 0.03), "skin", None), ("ellipse", (0.92, 0.51, 0.07, 0.03), "skin", None),
    ("poly", _TORSO_UP, "top", (0.31, 0.35, 0.41, 0.45)),
    ("poly", [(0.43, 0.11), (0.57, 0.11), (0.57, 0.18), (0.43, 0.18)], "skin", None),
]
_PERSON_SHAPES = {
    "facing": _UPRIGHT_BODY + [("ellipse", (0.5, 0.066, 0.19, 0.066), "skin", None),
                               ("ellipse", (0.5, 0.035, 0.19, 0.035), "hair", None)],
    "back": _UPRIGHT_BODY + [("ellipse", (0.5, 0.066, 0.19, 0.066), "hair", None)],
    "sideways": [
        ("poly", [(0.36, 0.52), (0.6, 0.52), (0.25, 0.95), (0.05, 0.95)], "pants", (0.78, 0.83)),
        ("poly", [(0.0, 0.94), (0.25, 0.94), (0.25, 1.0), (0.0, 1.0)], "shoe", None),
        ("poly", [(0.42, 0.52), (0.66, 0.52), (0.95, 0.95), (0.74, 0.95)], "pants", (0.78, 0.83)),
        ("poly", [(0.74, 0.94), (1.0, 0.94), (1.0, 1.0), (0.76, 1.0)], "shoe", None),
        ("poly", [(0.27, 0.17), (0.73, 0.17), (0.7, 0.55), (0.32, 0.55)], "top", (0.31, 0.35, 0.41, 0.45)),
        ("poly", [(0.42, 0.19), (0.6, 0.19), (0.72, 0.48), (0.56, 0.5)], "top", (0.33, 0.37)),
        ("ellipse", (0.65, 0.5, 0.09, 0.03), "skin", None),
        ("poly", [(0.43, 0.11), (0.57, 0.11), (0.57, 0.18), (0.43, 0.18)], "skin", None),
        ("ellipse", (0.52, 0.066, 0.25, 0.066), "skin", None),
        ("ellipse", (0.44, 0.05, 0.2, 0.05), "hair", None),
    ],
    # From behind, bent forward: the back is a foreshortened mound above the hips; the head is
    # hidden beyond it and the arms hang down in front of the legs.
    "bending": [
        ("poly", [(0.16, 0.45), (0.46, 0.45), (0.44, 0.94), (0.22, 0.94)], "pants", (0.72, 0.78)),
        ("poly", [(0.54, 0.45), (0.84, 0.45), (0.78, 0.94), (0.56, 0.94)], "pants", (0.72, 0.78)),
        ("poly", [(0.18, 0.93), (0.45, 0.93), (0.45, 1.0), (0.16, 1.0)], "shoe", None),
        ("poly", [(0.55, 0.93), (0.82, 0.93), (0.84, 1.0), (0.55, 1.0)], "shoe", None),
        ("poly", [(0.1, 0.28), (0.9, 0.28), (0.86, 0.52), (0.14, 0.52)], "pants", None),
        ("ellipse", (0.5, 0.2, 0.5, 0.2), "top", (0.12, 0.17, 0.24, 0.29)),
    ],
    # From behind, squatting: a small head on a torso that widens to the knees; cone-like.
    "squatting": [
        ("poly", [(0.02, 0.64), (0.98, 0.64), (1.0, 0.9), (0.0, 0.9)], "pants", (0.76, 0.82)),
        ("poly", [(0.07, 0.89), (0.42, 0.89), (0.42, 1.0), (0.04, 1.0)], "shoe", None),
        ("poly", [(0.58, 0.89), (0.93, 0.89), (0.96, 1.0), (0.58, 1.0)], "shoe", None),
        ("poly", [(0.26, 0.17), (0.74, 0.17), (0.93, 0.7), (0.07, 0.7)], "top", (0.36, 0.43, 0.52, 0.59)),
        ("ellipse", (0.5, 0.105, 0.17, 0.105), "hair", None),
    ],
    # From behind, sitting cross-legged on the ground: head, back, hips, the feet showing at the sides.
    "sitting": [
        ("poly", [(0.04, 0.8), (0.96, 0.8), (0.96, 1.0), (0.04, 1.0)], "pants", (0.88, 0.93)),
        ("poly", [(0.0, 0.9), (0.16, 0.88), (0.16, 1.0), (0.0, 1.0)], "shoe", None),
        ("poly", [(0.84, 0.88), (1.0, 0.9), (1.0, 1.0), (0.84, 1.0)], "shoe", None),
        ("poly", [(0.22, 0.2), (0.78, 0.2), (0.9, 0.84), (0.1, 0.84)], "top", (0.44, 0.51, 0.61, 0.68)),
        ("ellipse", (0.5, 0.115, 0.18, 0.115), "hair", None),
    ],
}

_CONE_BODY = [(0.38, 0.0), (0.62, 0.0), (0.9, 0.9), (0.1, 0.9)]


def _to_px(box, u, v):
    x0, y0, x1, y1 = box
    return np.column_stack([x0 + np.asarray(u) * (x1 - x0), y0 + np.asarray(v) * (y1 - y0)])


_SHAPES = {
    **{f"person:{posture}": shapes for posture, shapes in _PERSON_SHAPES.items()},
    "traffic_cone": [("poly", [(0.0, 0.9), (1.0, 0.9), (1.0, 1.0), (0.0, 1.0)], "base", None),
                     ("poly", _CONE_BODY, "body", (0.26, 0.38, 0.54, 0.66))],
    "traffic_light": [("poly", [(0, 0), (1, 0), (1, 1), (0, 1)], "housing", None)],
}


@functools.cache
def _shape_plan(name: str) -> tuple[list[tuple[str, object, str]], np.ndarray, np.ndarray]:
    """The silhouette ``name`` of :data:`_SHAPES` as draw steps in order: ("poly", its index among
    the polygons, colour key) or ("ellipse", (u, v, ru, rv), colour key), where a stripe band
    (colour key "stripe") follows the part it lies on; and every polygon's box-normalised
    vertices in one array with the offsets that split it."""
    steps: list[tuple[str, object, str]] = []
    polygons: list[list[tuple[float, float]]] = []

    def poly(vertices, key):
        steps.append(("poly", len(polygons), key))
        polygons.append(list(vertices))

    for kind, geom, colour_key, stripes in _SHAPES[name]:
        if kind == "poly":
            poly(geom, colour_key)
        else:
            steps.append(("ellipse", geom, colour_key))
        for k in range(0, len(stripes or ()), 2):
            v0, v1 = stripes[k], stripes[k + 1]
            if kind == "poly":
                quad = _band(geom, v0, v1)
            else:  # a band across an ellipse: its chord at the band's middle
                u, v, ru, rv = geom
                half = ru * math.sqrt(max(0.0, 1.0 - ((v0 + v1) / 2 - v) ** 2 / (rv * rv))) * 0.92
                quad = [(u - half, v0), (u + half, v0), (u + half, v1), (u - half, v1)]
            poly(quad, "stripe")
    vertices = np.array([uv for p in polygons for uv in p], dtype=np.float64)
    splits = np.cumsum([len(p) for p in polygons])[:-1]
    return steps, vertices, splits


def _draw_shapes(canvas: _Canvas, box, name: str, colours: dict[str, Colour | None], ident: int) -> None:
    """The silhouette ``name`` stretched over ``box``; its stripes only where ``colours`` has one."""
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    steps, vertices, splits = _shape_plan(name)
    uv = np.empty_like(vertices)
    uv[:, 0] = x0 + vertices[:, 0] * (x1 - x0)
    uv[:, 1] = y0 + vertices[:, 1] * (y1 - y0)
    pts = np.split(canvas._pts(uv), splits)
    for kind, geom, colour_key in steps:
        colour = colours.get(colour_key)
        if colour is None:
            continue        # no stripes on this look
        if kind == "poly":
            canvas.fill_pts(pts[geom], colour, ident)
        else:
            u, v, ru, rv = geom
            canvas.ellipse_px((x0 + u * bw, y0 + v * bh), (ru * bw, rv * bh), colour, ident)


# ------------------------------------------------------------------------------- scene
def _draw_backdrop(canvas: _Canvas, ego: EgoPose, road: Road, backdrop: Backdrop,
                   rng: np.random.Generator, lights: list[LightSource], depth_of: dict[int, float],
                   max_id: int, prop_ids: bool) -> int:
    """Sky, ground, road, markings and roadside props (ids below ``max_id``); returns the next free id.

    All of it is projected in a few array operations and drawn in the painter's order of the one
    prop at a time version. The props' ids feed only the depth map (for the triggers), so without
    ``prop_ids`` they are not drawn: the actors' visible fractions count the actors' own ids.
    """
    cam = canvas.camera
    w, h = cam.size
    horizon = min(max(math.floor(cam.horizon_row), 0), h)
    np.copyto(canvas.image, _sky_and_verge(w, h, horizon, tuple(backdrop.sky_top), tuple(backdrop.sky_horizon),
                                           tuple(backdrop.verge)))

    # Ground strips and lane dashes as (x from, x to, y from, y to) in the world; their ids stay 0.
    x0, x1 = ego.x - 5.0, ego.x + 400.0
    edge = road.half_width
    paint = (215, 215, 215)
    strips = [(x0, x1, edge, edge + road.sidewalk), (x0, x1, -edge - road.sidewalk, -edge), (x0, x1, -edge, edge)]
    strips += [(x0, x1, y - 0.07, y + 0.07) for y in (-edge + 0.15, edge - 0.15)]
    start = math.floor((ego.x - backdrop.dash_phase) / 9.0) * 9.0 + backdrop.dash_phase
    dash = np.arange(start, ego.x + 120.0, 9.0)
    rect = np.concatenate([np.array(strips)] + [
        np.column_stack([dash, dash + 3.0, np.full_like(dash, y - 0.07), np.full_like(dash, y + 0.07)])
        for y in (-edge + lane * road.lane_width for lane in range(1, road.lanes))])
    colours = [backdrop.sidewalk, backdrop.sidewalk, backdrop.asphalt] + [paint] * (len(rect) - 3)
    quads = np.zeros((len(rect), 4, 3))
    quads[..., 0] = rect[:, [0, 1, 1, 0]]
    quads[..., 1] = rect[:, [2, 2, 3, 3]]
    for pts, colour in zip(canvas.project_polys(ego.to_vehicle(quads)), colours):
        if pts is not None:
            cv2.fillPoly(canvas.image, [pts], colour, cv2.LINE_AA, _SHIFT)
    return _draw_props(canvas, ego, backdrop, rng, lights, depth_of, max_id, prop_ids)


@functools.lru_cache(maxsize=32)
def _sky_and_verge(width: int, height: int, horizon: int, sky_top: Colour, sky_horizon: Colour,
                   verge: Colour) -> np.ndarray:
    """The image before any polygon: the sky's gradient down to the horizon row, the verge below
    (read-only; the same for every frame of a backdrop and camera)."""
    image = np.empty((height, width, 3), np.uint8)
    if horizon > 0:
        ramp = np.linspace(0.0, 1.0, horizon, dtype=np.float32)[:, None]
        top, bottom = np.array(sky_top, np.float32), np.array(sky_horizon, np.float32)
        image[:horizon] = ((1 - ramp) * top + ramp * bottom)[:, None, :].astype(np.uint8)
    image[horizon:] = verge
    image.flags.writeable = False
    return image


_PROP_SHADE = np.array([_SHADE[name] for name in _FACE_NAMES])
_WINDOW_ROWS = 4
_WINDOWS_MAX_M = 90.0      # farther buildings are drawn without windows


@dataclass(frozen=True)
class _PropTable:
    """A backdrop's props as arrays, in the order buildings, trees, lamps: world ground points, kind
    (0 building, 1 tree, 2 lamp), tree height, the box's footprint corner offsets ``(N, 4)`` along
    and across it and its top, each face's shaded colour ``(N, 5, 3)``, window rows (buildings),
    and where a tree's crown or a lamp's head is (height, and a lamp's lean over the road)."""

    n_b: int
    n_t: int
    world: np.ndarray
    kind: np.ndarray
    tree_h: np.ndarray
    lx: np.ndarray
    ly: np.ndarray
    top: np.ndarray
    shaded: np.ndarray
    rows: np.ndarray
    head_z: np.ndarray
    head_lean: np.ndarray


def _prop_table(backdrop: Backdrop) -> _PropTable:
    """The backdrop's :class:`_PropTable`. A closed loop draws one backdrop every frame, so it is
    kept with it, for as long as its lists are the same objects of the same lengths (a backdrop is
    not meant to change once drawn)."""
    key = tuple((id(v), len(v)) for v in (backdrop.buildings, backdrop.trees, backdrop.lamps))
    cached = backdrop.__dict__.get("_props")
    if cached is not None and cached[0] == key:
        return cached[1]
    n_b, n_t, n_l = len(backdrop.buildings), len(backdrop.trees), len(backdrop.lamps)
    n = n_b + n_t + n_l
    buildings = np.array([b[:5] for b in backdrop.buildings], dtype=np.float64).reshape(n_b, 5)
    trees = np.array(backdrop.trees, dtype=np.float64).reshape(n_t, 3)
    lamps = np.array(backdrop.lamps, dtype=np.float64).reshape(n_l, 2)
    world = np.concatenate([buildings[:, :2], trees[:, :2], lamps])
    kind = np.repeat([0, 1, 2], [n_b, n_t, n_l])
    tree_h = np.zeros(n)
    tree_h[kind == 1] = trees[:, 2]
    # Each prop's box: a building at its size and the road's heading, a tree's trunk, a lamp's pole.
    length = np.where(kind == 1, 0.3, 0.15)
    width = length.copy()
    top = np.where(kind == 1, tree_h * 0.55, 6.5)
    length[:n_b], width[:n_b], top[:n_b] = buildings[:, 2], buildings[:, 3], buildings[:, 4]
    base = np.array([(40, 60, 80), (110, 110, 115)], dtype=np.float64)[np.maximum(kind - 1, 0)]
    base[:n_b] = np.array([b[5] for b in backdrop.buildings], dtype=np.float64).reshape(n_b, 3)
    rows = np.zeros(n, dtype=np.int64)
    rows[:n_b] = np.minimum(_WINDOW_ROWS, np.maximum(1, (buildings[:, 4] / 4.0).astype(np.int64)))
    table = _PropTable(
        n_b, n_t, world, kind, tree_h, _UNIT_FOOTPRINT[:, 0] * length[:, None], _UNIT_FOOTPRINT[:, 1] * width[:, None],
        top[:, None], np.clip(base[:, None, :] * _PROP_SHADE[None, :, None], 0, 255).astype(np.int64), rows,
        np.where(kind == 1, tree_h * 0.68, 6.4), np.where(kind == 2, 0.8, 0.0))
    for array in vars(table).values():
        if isinstance(array, np.ndarray):
            array.flags.writeable = False
    backdrop.__dict__["_props"] = (key, table)
    return table


def _prop_plan(backdrop: Backdrop, sel: np.ndarray, facing: np.ndarray, windowed: np.ndarray, table: _PropTable):
    """Which polygons the selected props ``sel`` draw and in what order, given the faces that face
    the camera ``(S, 5)`` and the props near enough for windows ``(S,)``: faces ``(fp, ff)``,
    windows on faces ``(wp, wf)`` as weights on their corners (:func:`_sub_quad_weights`), the draw order over the
    faces-then-windows list, where each prop's polygons end in it, and their colours in that order.

    Consecutive frames of a closed loop mostly see the same of these, so the last plan is kept
    with the backdrop, keyed by them and the table it was made from."""
    key = (sel.tobytes(), facing.tobytes(), windowed.tobytes())
    cached = backdrop.__dict__.get("_prop_plan")
    if cached is not None and cached[0] is table and cached[1] == key:
        return cached[2]
    s = len(sel)
    rows = table.rows[sel]
    slot = np.arange(_WINDOW_ROWS)
    has_window = (windowed[:, None, None] & facing[:, :4, None] & (slot[None, None, :] < rows[:, None, None]))
    wp, wf, wr = np.nonzero(has_window)                                              # (S, 4, R)
    t0 = (wr + 0.35) / rows[wp]
    fp, ff = np.nonzero(facing)
    # Draw order: prop, then face, then the face itself before its windows.
    keys = np.concatenate([(fp * 5 + ff) * (_WINDOW_ROWS + 1), (wp * 5 + wf) * (_WINDOW_ROWS + 1) + 1 + wr])
    owner = np.concatenate([fp, wp])
    ranked = np.argsort(keys, kind="stable")
    colours = np.concatenate([table.shaded[sel[fp], ff], np.broadcast_to(np.array([90, 80, 70]), (len(wp), 3))])
    # A prop's polygons end where the next prop's begin; its crown or lamp head comes after them.
    ends = np.searchsorted(owner[ranked], np.arange(s), side="right")
    plan = (fp, ff, wp, wf, _sub_quad_weights(0.1, 0.9, t0, t0 + 0.3 / rows[wp]), ranked, ends.tolist(),
            colours[ranked].tolist())
    backdrop.__dict__["_prop_plan"] = (table, key, plan)
    return plan


def _draw_props(canvas: _Canvas, ego: EgoPose, backdrop: Backdrop, rng: np.random.Generator,
                lights: list[LightSource], depth_of: dict[int, float], max_id: int, prop_ids: bool) -> int:
    """Buildings, trees and street lamps, far to near along the road (props beside the road do not
    overlap much sideways); a prop's faces in :data:`_FACES` order, each followed by its windows,
    then a tree's crown or a lamp's head."""
    cam = canvas.camera
    table = _prop_table(backdrop)
    n_b, n_t, kind = table.n_b, table.n_t, table.kind
    if len(kind) == 0:
        return 1
    # The props' ground points in the vehicle frame (as EgoPose.to_vehicle).
    dx, dy = table.world[:, 0] - ego.x, table.world[:, 1] - ego.y
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    ax, ay = c * dx + s * dy, -s * dx + c * dy
    heading = np.where(kind == 0, -ego.heading, 0.0)[:, None]
    corners = _footprint_corners(ax[:, None], ay[:, None], np.cos(heading), np.sin(heading), table.lx, table.ly,
                                 0.0, table.top)
    # A trunk or pole counts as in view where its crown or lamp (leaning over the road) could be.
    lean = np.where(kind == 0, 0.0, np.copysign(np.where(kind == 1, table.tree_h * 0.3, 1.0), -ay))
    probe = corners.copy()
    probe[..., 1] += lean[:, None]
    drawable = (-30.0 < ax) & (ax < 220.0) & _in_view(cam, probe) & ((kind == 0) | (ax >= 1.0))
    # The ids left after the props belong to the actors: the farthest props get theirs first.
    order = np.argsort(-ax, kind="stable")
    sel = order[drawable[order]][:max(0, max_id - 1)]
    if len(sel) == 0:
        return 1

    faces, facing = _box_faces(corners[sel], canvas.cam_pos)                      # (S, 5, 4, 3), (S, 5)
    # Windows: rows on each side face of a building nearer than _WINDOWS_MAX_M.
    windowed = (kind[sel] == 0) & (ax[sel] <= _WINDOWS_MAX_M)
    fp, ff, wp, wf, windows, ranked, ends, colours = _prop_plan(backdrop, sel, facing, windowed, table)
    polys = np.concatenate([faces[fp, ff], windows @ faces[wp, wf]])
    pts = canvas.project_polys(polys[ranked])

    sel_ay = ay[sel]
    tops = np.column_stack([ax[sel], sel_ay - np.copysign(table.head_lean[sel], sel_ay), table.head_z[sel]])
    top_uv, top_depth = cam.project(tops)
    # Lamp heads (r·1.5 × r·0.6) and crowns (r × r·1.1) as ellipse_px places them, all at once.
    lamp = kind[sel] == 2
    reach = np.maximum(top_depth, _NEAR)
    r_lamp, r_tree = cam.focal * 0.25 / reach, cam.focal * table.tree_h[sel] * 0.28 / reach
    scale = 1 << _SHIFT
    centres = np.round((top_uv - 0.5) * scale).astype(np.int64).tolist()
    half_axes = np.maximum(1, np.round(np.column_stack([np.where(lamp, r_lamp * 1.5, r_tree),
                                                        np.where(lamp, r_lamp * 0.6, r_tree * 1.1)]) * scale)
                           .astype(np.int64)).tolist()
    image, ids = canvas.image, canvas.ids
    drawn = 0
    for i, (k, end, uv, r, centre, half) in enumerate(zip(sel.tolist(), ends, top_uv.tolist(), r_lamp.tolist(),
                                                          centres, half_axes)):
        ident = i + 1
        for j in range(drawn, end):
            if pts[j] is not None:
                cv2.fillPoly(image, [pts[j]], colours[j], cv2.LINE_AA, _SHIFT)
                if prop_ids:
                    cv2.fillPoly(ids, [pts[j]], ident, cv2.LINE_8, _SHIFT)
        drawn = end
        if k >= n_b + n_t:
            canvas.ellipse_fixed(tuple(centre), tuple(half), (200, 220, 230), ident if prop_ids else None)
            lights.append(LightSource(uv[0], uv[1], max(1.0, r * 0.8), (120, 200, 255), 0.5))
        elif k >= n_b:
            shade = 110 + int(rng.integers(0, 40))
            canvas.ellipse_fixed(tuple(centre), tuple(half), (40, shade, 50), ident if prop_ids else None)
        depth_of[ident] = max(float(ax[k]), 1.0)
    return len(sel) + 1


def _in_view(camera: Camera, corners: np.ndarray) -> np.ndarray:
    """Per box ``(..., 8, 3)``: False when it certainly projects outside the image (a cheap frustum test)."""
    uv, depth = camera.project(corners)
    ahead = depth > _NEAR
    u = uv[..., 0]
    right_most = np.where(ahead, u, -np.inf).max(axis=-1)
    left_most = np.where(ahead, u, np.inf).min(axis=-1)
    same_side = (corners[..., 1] > 0).all(axis=-1) | (corners[..., 1] < 0).all(axis=-1)
    return ahead.any(axis=-1) & ~(same_side & ((right_most < 0) | (left_most > camera.image_width)))



def _place(actors: Sequence[Actor], ego: EgoPose) -> list[_Placed]:
    if not actors:
        return []
    where = ego.to_vehicle(np.array([[a.x, a.y, 0.0] for a in actors], dtype=np.float64)).tolist()
    return [_Placed(a, i, v[0], v[1], a.heading - ego.heading) for i, (a, v) in enumerate(zip(actors, where))]


def _extent_box(p: _Placed) -> tuple[float, ...]:
    """(centre ahead, centre left, heading, length, width, bottom, top) of the box that bounds the
    actor's label box, in the vehicle frame; a person's, cone's, sign's or light's footprint is
    aligned with the viewing ray (a billboard's box)."""
    a = p.actor
    if a.cls in VEHICLE_SIZE:
        length, width, height = VEHICLE_SIZE[a.cls]
        return p.cx, p.cy, p.heading, length, width, 0.0, height
    bearing = math.atan2(p.cy, p.cx)
    if a.cls == "person":
        depth, width = POSTURE_FOOTPRINT[a.posture]
        scale = a.height / 1.75
        return p.cx, p.cy, bearing, depth * scale, width * scale, 0.0, a.height * POSTURE_HEIGHT[a.posture]
    if a.cls == "traffic_cone":
        length, width, height = CONE_SIZE
        return p.cx, p.cy, bearing, length, width, 0.0, height
    if a.cls == "traffic_sign":
        return p.cx, p.cy, bearing, 0.05, SIGN_PLATE, SIGN_BOTTOM, SIGN_BOTTOM + SIGN_PLATE
    d, w, hgt = LIGHT_HOUSING
    return p.cx, p.cy, bearing, d, w, LIGHT_BOTTOM, LIGHT_BOTTOM + hgt


# Ground shadows (grown footprint, darkness of the asphalt) of the actors that cast one.
_SHADOWS = {**{cls: (1.08, 0.55) for cls in VEHICLE_SIZE}, "person": (1.3, 0.6), "traffic_cone": (1.2, 0.6)}


def _locate(canvas: _Canvas, placed: list[_Placed]) -> None:
    """Every placed actor's extent, distance (its nearest ground point ahead), projected box and
    shadow polygon, all actors in one array pass."""
    corners = _box_corners(*np.array([_extent_box(p) for p in placed]).T)          # (P, 8, 3)
    uv, depth = canvas.camera.project(corners)
    in_front = (depth >= _NEAR).all(axis=1)
    boxes = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    bottom = corners[:, :4].copy()
    centre = bottom.sum(axis=1) / 4
    grow = np.array([_SHADOWS.get(p.actor.cls, (1.0, 1.0))[0] for p in placed])[:, None, None]
    bottom[..., :2] = centre[:, None, :2] + (bottom[..., :2] - centre[:, None, :2]) * grow
    bottom[..., 2] = 0.0
    shadows = canvas.project_polys(bottom)
    for p, c, d, ok, box, shadow in zip(placed, corners, corners[:, :4, 0].min(axis=1).tolist(), in_front.tolist(),
                                        boxes, shadows):
        p.corners, p.distance, p.box, p.shadow = c, d, box if ok else None, shadow


def _draw_pole(canvas: _Canvas, p: _Placed, top: float, ident: int) -> None:
    corners = _box_corners(p.cx + 0.05, p.cy, 0.0, 0.08, 0.08, 0.0, top)
    _draw_box(canvas, corners, (120, 120, 125), ident)


def _draw_actor(canvas: _Canvas, p: _Placed, ident: int, rng: np.random.Generator,
                lights: list[LightSource], backdrop: Backdrop) -> None:
    """The actor ``p`` (located: its extent projects to ``p.box``, xyxy pixels)."""
    a, box = p.actor, p.box
    if a.cls in _SHADOWS:
        canvas.fill_pts(p.shadow, _shade(backdrop.asphalt, _SHADOWS[a.cls][1]), 0)
    if a.cls in VEHICLE_SIZE:
        _draw_vehicle(canvas, p, ident, rng, lights)
        return
    if a.cls == "person":
        _draw_shapes(canvas, box, f"person:{a.posture}", _person_look(a, rng), ident)
    elif a.cls == "traffic_cone":
        jitter = rng.integers(-10, 10, 3)
        body = tuple(min(255, max(0, c + j)) for c, j in zip(ORANGE, jitter.tolist()))
        _draw_shapes(canvas, box, "traffic_cone", {"base": (35, 35, 40), "body": body, "stripe": CONE_WHITE}, ident)
    elif a.cls == "traffic_sign":
        _draw_pole(canvas, p, SIGN_BOTTOM, ident)
        _draw_sign(canvas, box, int(rng.integers(0, 4)), ident)
    else:
        _draw_pole(canvas, p, LIGHT_BOTTOM, ident)
        _draw_shapes(canvas, box, "traffic_light", {"housing": (30, 32, 30)}, ident)
        lit = int(rng.integers(0, 3))
        colours = ((40, 40, 230), (30, 190, 240), (90, 220, 40))
        for k in range(3):
            v = (k + 0.5) / 3
            x0, y0, x1, y1 = box
            centre = (x0 + 0.5 * (x1 - x0), y0 + v * (y1 - y0))
            r = 0.32 * (x1 - x0)
            colour = colours[k] if k == lit else _shade(colours[k], 0.3)
            canvas.ellipse_px(centre, (r, r), colour, ident)
            if k == lit:
                lights.append(LightSource(centre[0], centre[1], max(1.0, r), colours[k], 0.8))


def _draw_sign(canvas: _Canvas, box, kind: int, ident: int) -> None:
    x0, y0, x1, y1 = box
    cx, cy, rx, ry = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    if kind == 0:      # prohibitory: red ring, white disc
        canvas.ellipse_px((cx, cy), (rx, ry), (40, 40, 200), ident)
        canvas.ellipse_px((cx, cy), (rx * 0.72, ry * 0.72), (240, 240, 240), ident)
    elif kind == 1:    # mandatory: blue disc, white arrow
        canvas.ellipse_px((cx, cy), (rx, ry), (170, 90, 20), ident)
        canvas.fill_px(_to_px(box, (0.42, 0.58, 0.58, 0.42), (0.3, 0.3, 0.75, 0.75)), (240, 240, 240), ident)
    elif kind == 2:    # warning: red triangle, white inside
        canvas.fill_px(_to_px(box, (0.5, 1.0, 0.0), (0.0, 1.0, 1.0)), (40, 40, 200), ident)
        canvas.fill_px(_to_px(box, (0.5, 0.82, 0.18), (0.25, 0.88, 0.88)), (240, 240, 240), ident)
    else:              # information: blue square with a white symbol
        canvas.fill_px(_to_px(box, (0, 1, 1, 0), (0, 0, 1, 1)), (160, 80, 20), ident)
        canvas.fill_px(_to_px(box, (0.3, 0.7, 0.7, 0.3), (0.2, 0.2, 0.6, 0.6)), (240, 240, 240), ident)


def render_frame(camera: Camera, ego: EgoPose, actors: Sequence[Actor], triggers: Sequence[Trigger] = (),
                 seed: int = 0, *, backdrop: Backdrop | None = None,
                 road: Road | None = None) -> tuple[np.ndarray, list[ObjectLabel]]:
    """Render one frame: (BGR uint8 image of ``camera.size``, labels of the visible actors).

    ``seed`` drives everything random in the frame (appearance jitter, trigger noise and, without
    ``backdrop``, the surroundings), so the same arguments give the same image. Each label's
    ``ident`` is the actor's ``ident`` (or its index in ``actors``).
    """
    road = road or Road()
    rng = np.random.Generator(np.random.PCG64(seed))     # default_rng(seed)'s stream, without its dispatch
    if backdrop is None:
        backdrop = Backdrop.random(rng, road, ego.x - 20.0, ego.x + 250.0)
    canvas = _Canvas(camera)
    lights: list[LightSource] = []
    depth_of: dict[int, float] = {}
    if len(actors) > _MAX_ACTORS:
        raise InputError(f"at most {_MAX_ACTORS} actors per frame, got {len(actors)}")
    depth_needed = any(t.severity > 0 for t in triggers)
    next_id = _draw_backdrop(canvas, ego, road, backdrop, rng, lights, depth_of, 255 - len(actors), depth_needed)

    placed = [p for p in _place(actors, ego) if p.cx > 0.0]
    if placed:
        _locate(canvas, placed)
    placed.sort(key=lambda p: -p.distance)
    w, h = camera.size
    drawn: list[tuple[_Placed, int, np.ndarray, int]] = []
    for p in placed:
        box = p.box
        if box is None or box[2] <= 0 or box[0] >= w or box[3] <= 0 or box[1] >= h:
            continue
        ident = next_id
        next_id += 1
        depth_of[ident] = p.distance
        _draw_actor(canvas, p, ident, rng, lights, backdrop)
        clipped = _clip_box(box, w, h)
        full = _count(canvas.ids, clipped, ident)
        drawn.append((p, ident, box, full))

    labels = []
    for p, ident, box, full in drawn:
        clipped = _clip_box(box, w, h)
        area = max((box[2] - box[0]) * (box[3] - box[1]), 1e-9)
        inside = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1]) / area
        visible = (_count(canvas.ids, clipped, ident) / full if full else 0.0) * inside
        if visible < MIN_VISIBLE or clipped[2] - clipped[0] < 1.0 or clipped[3] - clipped[1] < 1.0:
            continue
        a = p.actor
        degraded = degradation(triggers, p.distance)
        key = a.is_low_posture or degraded >= KEY_DEGRADATION or visible < KEY_VISIBLE
        labels.append(ObjectLabel(
            cls=a.class_index, box=tuple(clipped.round(3).tolist()), key=bool(key),
            ident=a.ident if a.ident >= 0 else p.index, distance=round(p.distance, 3), lateral=round(p.cy, 3),
            posture=a.posture if a.cls == "person" else None, look=a.look if a.cls == "person" else None,
            visible=round(float(visible), 3), degradation=round(float(degraded), 3),
        ))

    image = canvas.image
    if depth_needed:
        depth = _depth_map(camera, canvas.ids, depth_of)
        out = apply_triggers(image.astype(np.float32), depth, triggers, lights, camera.horizon_row, rng)
        image = np.clip(out, 0, 255).astype(np.uint8)
    return image, labels


def _clip_box(box: np.ndarray, w: int, h: int) -> np.ndarray:
    return np.array([max(box[0], 0.0), max(box[1], 0.0), min(box[2], float(w)), min(box[3], float(h))])


def _count(ids: np.ndarray, box: np.ndarray, ident: int) -> int:
    x0, y0 = int(math.floor(box[0])), int(math.floor(box[1]))
    x1, y1 = int(math.ceil(box[2])), int(math.ceil(box[3]))
    return int(np.count_nonzero(ids[max(y0 - 1, 0):y1 + 1, max(x0 - 1, 0):x1 + 1] == ident))


def _depth_map(camera: Camera, ids: np.ndarray, depth_of: dict[int, float]) -> np.ndarray:
    rows = camera.ground_range(np.arange(ids.shape[0]) + 0.5)
    row_depth = np.where(np.isfinite(rows), np.minimum(rows, _SKY_DEPTH), _SKY_DEPTH).astype(np.float32)
    lut = np.zeros(256, np.float32)
    for ident, d in depth_of.items():
        lut[ident] = d
    return np.where(ids == 0, row_depth[:, None], lut[ids])

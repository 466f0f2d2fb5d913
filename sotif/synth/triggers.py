"""Trigger conditions (the environmental side of perception SOTIF) with a severity knob in [0, 1].

Each trigger degrades the rendered frame as a function of its severity and, where physics says so,
of the depth of every pixel (fog attenuates far objects more). The same severity drives the key
(hard-object) flag of the labels through :func:`degradation`, so "hard" means "degraded by the
trigger at this object's range", never a second, unrelated knob.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sotif.errors import InputError

# name → (PeSOTIF-style folder, reach in metres: the range at which severity 1 degrades an object
# completely; degradation grows linearly with range up to it).
TRIGGERS: dict[str, tuple[str, float]] = {
    "rain": ("Rain", 50.0),
    "snow": ("Snow", 40.0),
    "particulate": ("Particulate", 28.0),
    "illumination": ("Illumination", 34.0),
    "motion_blur": ("MotionBlur", 45.0),
    "sensor_noise": ("SensorNoise", 45.0),
}

# Degradation at which an object counts as key (hard); see docs/fidelity.md, "Synthetic world".
KEY_DEGRADATION = 0.5


@dataclass(frozen=True)
class Trigger:
    name: str
    severity: float

    def __post_init__(self) -> None:
        if self.name not in TRIGGERS:
            raise InputError(f"unknown trigger {self.name!r}; choose from {', '.join(TRIGGERS)}")
        if not (isinstance(self.severity, (int, float)) and math.isfinite(self.severity)):
            raise InputError(f"trigger {self.name}: severity must be a number, got {self.severity!r}")
        if not 0.0 <= self.severity <= 1.0:
            raise InputError(f"trigger {self.name}: severity must lie in [0, 1], got {self.severity}")

    @property
    def folder(self) -> str:
        return TRIGGERS[self.name][0]


def parse_trigger(text: str) -> tuple[str, float | None]:
    """``"rain"`` or ``"rain:0.7"`` → (name, severity or None); bad names/severities raise InputError."""
    name, sep, value = text.partition(":")
    name = name.strip().lower()
    if name not in TRIGGERS:
        raise InputError(f"unknown trigger {name!r}; choose from {', '.join(TRIGGERS)}")
    if not sep:
        return name, None
    try:
        severity = float(value)
    except ValueError:
        raise InputError(f"trigger {name}: severity {value!r} is not a number") from None
    return name, Trigger(name, severity).severity


def degradation(triggers: Sequence[Trigger], distance: np.ndarray | float) -> np.ndarray | float:
    """How much the triggers degrade an object at ``distance`` m, in [0, 1].

    Each trigger contributes ``min(1, severity · distance / reach)``; contributions combine like
    independent losses, ``1 − Π (1 − d_k)``.
    """
    d = np.asarray(distance, dtype=np.float64)
    keep = np.ones_like(d)
    for trig in triggers:
        reach = TRIGGERS[trig.name][1]
        keep = keep * (1.0 - np.clip(trig.severity * d / reach, 0.0, 1.0))
    out = 1.0 - keep
    return float(out) if np.ndim(out) == 0 else out


@dataclass(frozen=True)
class LightSource:
    """A lamp in the image (tail/head light, traffic light, street lamp) that glows at night."""

    u: float
    v: float
    radius: float
    colour: tuple[int, int, int]
    strength: float = 1.0


def apply_triggers(image: np.ndarray, depth: np.ndarray, triggers: Iterable[Trigger],
                   lights: Sequence[LightSource], horizon_row: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Degrade a float32 BGR image in [0, 255] (``depth`` in metres per pixel) in place and return it.

    The order follows the light path: illumination changes the scene, fog scatters between scene
    and lens, rain and snow fall in front of it, and the sensor blurs and adds noise last.
    """
    by_name = {t.name: t.severity for t in triggers if t.severity > 0.0}
    h, w = image.shape[:2]
    scale = w / 640.0  # effect sizes are tuned at 640 px wide
    night = by_name.get("illumination", 0.0)
    if night:
        _low_light(image, night, lights, horizon_row, scale, rng)
    if "particulate" in by_name:
        _particulate(image, depth, by_name["particulate"], night, rng)
    if night:
        _glow(image, lights, night, scale)
    if "rain" in by_name:
        _rain(image, by_name["rain"], scale, rng)
    if "snow" in by_name:
        _snow(image, by_name["snow"], scale, rng)
    if "motion_blur" in by_name:
        image = _motion_blur(image, by_name["motion_blur"], scale, rng)
    if "sensor_noise" in by_name:
        _sensor_noise(image, by_name["sensor_noise"], rng)
    return image


def _channels(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The B, G and R planes of an ``(H, W, 3)`` image, as views. Scaling or shifting the image by
    an ``(H, W)`` plane one channel at a time gives the values of broadcasting the plane over the
    channels, where numpy's inner loop would run over three values at a time (about 3× slower)."""
    return image[..., 0], image[..., 1], image[..., 2]


def _low_light(image, s, lights, horizon_row, scale, rng) -> None:
    h, w = image.shape[:2]
    gain = 1.0 - 0.82 * s
    # The ego's own headlights light the road close ahead: a soft trapezoid at the bottom.
    beam = np.zeros((h, w), np.float32)
    top = int(horizon_row + 0.35 * (h - horizon_row))
    pts = np.array([[0.18 * w, h], [0.82 * w, h], [0.58 * w, top], [0.42 * w, top]], np.int32)
    cv2.fillConvexPoly(beam, pts, 1.0)
    beam = cv2.GaussianBlur(beam, (0, 0), max(2.0, 18 * scale))
    rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    lit = gain + (1.0 - gain) * 0.75 * beam * rows
    for channel in _channels(image):
        channel *= lit
    # Sodium street-lamp tint and a bluish sky at night.
    image[..., 0] *= 0.9 + 0.2 * float(rng.random())
    image[..., 2] *= 1.0 + 0.1 * s


def _glow(image, lights, s, scale) -> None:
    if not lights:
        return
    h, w = image.shape[:2]
    glow = np.zeros_like(image)
    for L in lights:
        r = max(1, int(round(L.radius * (1.0 + 2.0 * s))))
        cv2.circle(glow, (int(L.u), int(L.v)), r, tuple(float(c) * L.strength for c in L.colour), -1, cv2.LINE_AA)
    sigma = max(1.5, 6.0 * scale * (0.5 + s))
    image += glow * 0.8 + cv2.GaussianBlur(glow, (0, 0), sigma) * (1.5 * s)
    # Lens glare: the strongest lamps (oncoming headlights) smear into a horizontal streak.
    strong = [L for L in lights if L.strength >= 1.0]
    if strong and s > 0.3:
        streak = np.zeros_like(image)
        for L in strong:
            length = int(w * 0.08 * s)
            cv2.line(streak, (int(L.u) - length, int(L.v)), (int(L.u) + length, int(L.v)),
                     (200, 220, 255), max(1, int(2 * scale)), cv2.LINE_AA)
        image += cv2.GaussianBlur(streak, (0, 0), max(1.0, 3 * scale)) * s


def _particulate(image, depth, s, night, rng) -> None:
    beta = 0.085 * s  # visibility (5 % contrast) ≈ 3 / beta: 35 m at severity 1
    t = np.exp(-beta * np.minimum(depth, 400.0)).astype(np.float32)
    tone = 205.0 * (1.0 - 0.75 * night) + 20.0 * float(rng.random())
    # Dust is yellowish-grey, fog neutral grey: a random mixture of the two.
    yellow = float(rng.random()) * 0.25
    colour = np.array([tone * (1.0 - yellow), tone * (1.0 - 0.3 * yellow), tone], np.float32)
    veil = 1.0 - t
    for channel, airlight in zip(_channels(image), colour):
        channel *= t
        channel += veil * airlight


def _rain(image, s, scale, rng) -> None:
    h, w = image.shape[:2]
    image *= 1.0 - 0.25 * s  # overcast
    layer = np.zeros((h, w), np.float32)
    n = int(900 * s * (w * h) / (640 * 384))
    angle = rng.uniform(-0.35, 0.35)
    length = (10 + 25 * s) * scale
    xs = rng.uniform(0, w, n)
    ys = rng.uniform(0, h, n)
    dx, dy = math.sin(angle) * length, math.cos(angle) * length
    for x, y, a in zip(xs, ys, rng.uniform(0.3, 1.0, n)):
        cv2.line(layer, (int(x), int(y)), (int(x + dx), int(y + dy)), float(a), 1, cv2.LINE_AA)
    layer = cv2.GaussianBlur(layer, (0, 0), 0.6 + 0.4 * scale)
    streaks = layer * (110.0 * s)
    for channel in _channels(image):
        channel += streaks
    # Water on the lens: a slight overall blur.
    k = 1 + 2 * int(round(1.5 * s * scale + 0.25))
    if k > 1:
        image[:] = cv2.GaussianBlur(image, (k, k), 0)


def _snow(image, s, scale, rng) -> None:
    h, w = image.shape[:2]
    image *= 1.0 - 0.15 * s
    image += 40.0 * s  # diffuse bright sky
    layer = np.zeros((h, w), np.float32)
    n = int(1400 * s * (w * h) / (640 * 384))
    for x, y, r in zip(rng.uniform(0, w, n), rng.uniform(0, h, n), rng.gamma(2.0, 0.9, n)):
        cv2.circle(layer, (int(x), int(y)), max(1, int(r * scale + 0.5)), 1.0, -1, cv2.LINE_AA)
    layer = cv2.GaussianBlur(layer, (0, 0), 0.7 * max(scale, 0.5))
    cover = np.clip(layer, 0, 1)
    keep, flakes = 1.0 - 0.85 * cover, cover * 0.85 * 245.0
    for channel in _channels(image):
        channel *= keep
        channel += flakes


def _motion_blur(image, s, scale, rng) -> np.ndarray:
    length = max(1, int(round(18 * s * scale)))
    if length < 2:
        return image
    kernel = np.zeros((length, length), np.float32)
    angle = rng.uniform(-0.3, 0.3)
    c = (length - 1) / 2.0
    dx, dy = math.cos(angle) * c, math.sin(angle) * c
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel)


def _sensor_noise(image, s, rng) -> None:
    h, w = image.shape[:2]
    sigma = 4.0 + 32.0 * s
    grain = rng.normal(0.0, sigma, (h, w)).astype(np.float32) * 0.6      # one value for all three channels
    for channel in _channels(image):
        channel += grain
    image += rng.normal(0.0, sigma * 0.5, (h, w, 3)).astype(np.float32)

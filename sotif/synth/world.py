"""What lives in the synthetic world: the road, the ego pose and the actors on it.

World coordinates: x along the road, y to the left of the road's centre line, z up (metres); a
heading is measured from +x towards +y. The ego pose places the camera's vehicle frame in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sotif.errors import InputError
from sotif.quantify.types import PESOTIF_CLASSES

CLASS_INDEX = {name: i for i, name in enumerate(PESOTIF_CLASSES)}

# Classes the renderer can draw (PeSOTIF names; the other PeSOTIF classes never appear).
DRAWN_CLASSES = ("car", "bus", "truck", "person", "traffic_sign", "traffic_light", "traffic_cone")

# Person postures. The three upright ones name which side of the body faces the camera; the
# low postures are drawn from behind, as in the paper's scenario (a worker bending, squatting or
# sitting with the back to the vehicle).
UPRIGHT_POSTURES = ("facing", "sideways", "back")
LOW_POSTURES = ("bending", "squatting", "sitting")
POSTURES = UPRIGHT_POSTURES + LOW_POSTURES

# Height of the body in each posture as a fraction of the standing height, and the footprint
# (depth along the viewing ray, width across it) in metres.
POSTURE_HEIGHT = {"facing": 1.0, "sideways": 1.0, "back": 1.0, "bending": 0.72, "squatting": 0.56, "sitting": 0.5}
POSTURE_FOOTPRINT = {
    "facing": (0.3, 0.5), "sideways": (0.5, 0.34), "back": (0.3, 0.5),
    "bending": (0.8, 0.55), "squatting": (0.6, 0.6), "sitting": (0.9, 0.6),
}

PERSON_LOOKS = ("casual", "sanitation")

# Vehicle body (length, width, height) in metres.
VEHICLE_SIZE = {"car": (4.5, 1.8, 1.5), "bus": (11.0, 2.5, 3.2), "truck": (8.0, 2.5, 3.4)}
CONE_SIZE = (0.36, 0.36, 0.7)
SIGN_PLATE = 0.75          # side of the square sign plate
SIGN_BOTTOM = 2.0          # height of the plate's lower edge
LIGHT_HOUSING = (0.3, 0.35, 1.0)   # depth, width, height of a traffic-light housing
LIGHT_BOTTOM = 3.2


@dataclass(frozen=True)
class EgoPose:
    """The camera vehicle in world coordinates: position (m) and heading (rad)."""

    x: float = 0.0
    y: float = -1.75
    heading: float = 0.0

    def to_vehicle(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` → the ego vehicle's frame (x ahead, y left, z up)."""
        p = np.asarray(points, dtype=np.float64)
        dx, dy = p[..., 0] - self.x, p[..., 1] - self.y
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.stack([c * dx + s * dy, -s * dx + c * dy, p[..., 2]], axis=-1)


@dataclass(frozen=True)
class Actor:
    """One object: PeSOTIF class, position of its footprint centre (world m) and heading (rad).

    ``posture`` and ``look`` apply to persons; ``height`` is a person's standing height (m).
    ``colour`` is BGR (vehicles' paint, a casual person's shirt); None lets the renderer pick.
    """

    cls: str
    x: float
    y: float
    heading: float = 0.0
    posture: str = "facing"
    look: str = "casual"
    height: float = 1.75
    colour: tuple[int, int, int] | None = None
    ident: int = -1      # stable id for tracking ground truth across frames; -1 = its list index

    def __post_init__(self) -> None:
        if self.cls not in DRAWN_CLASSES:
            raise InputError(f"unknown actor class {self.cls!r}; the renderer draws {', '.join(DRAWN_CLASSES)}")
        if self.cls == "person":
            if self.posture not in POSTURES:
                raise InputError(f"unknown posture {self.posture!r}; expected one of {', '.join(POSTURES)}")
            if self.look not in PERSON_LOOKS:
                raise InputError(f"unknown look {self.look!r}; expected one of {', '.join(PERSON_LOOKS)}")
            if not 0.5 <= self.height <= 2.5:
                raise InputError(f"person height {self.height} m is outside [0.5, 2.5]")
        if not (math.isfinite(self.x) and math.isfinite(self.y) and math.isfinite(self.heading)):
            raise InputError(f"actor position/heading must be finite, got ({self.x}, {self.y}, {self.heading})")

    @property
    def class_index(self) -> int:
        return CLASS_INDEX[self.cls]

    @property
    def is_low_posture(self) -> bool:
        return self.cls == "person" and self.posture in LOW_POSTURES


@dataclass(frozen=True)
class Road:
    """A straight road along world x: ``lanes`` lanes of ``lane_width`` m, centred on y = 0."""

    lanes: int = 2
    lane_width: float = 3.5
    sidewalk: float = 3.0

    @property
    def half_width(self) -> float:
        return self.lanes * self.lane_width / 2.0

    def lane_centre(self, lane: int) -> float:
        """y of lane ``lane`` counted from the right (0 = rightmost)."""
        return -self.half_width + (lane + 0.5) * self.lane_width


@dataclass
class Scene:
    """Everything one frame shows: road, ego pose, actors and the background's random choices."""

    actors: list[Actor]
    ego: EgoPose = field(default_factory=EgoPose)
    road: Road = field(default_factory=Road)
    seed: int = 0          # drives the background (sky, buildings, trees) and trigger noise

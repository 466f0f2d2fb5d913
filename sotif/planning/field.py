"""Uncertainty-aware potential fields (eqs 6-13) and the road they live on.

Each formula is written once over a math namespace ``m`` (``numpy`` for maps and checks,
``casadi`` inside the MPC), so plotting, tests and the optimiser all evaluate the same expression.

Amplitude design (docs/fidelity.md, Planning): eq 6's intensity is ``a_c = k·λ_y²``. With a fixed
amplitude a wider field is flatter and can push the ego vehicle *less*; scaling with λ_y² makes the
lateral repulsion ``k·|d_y|·exp(-d_y²/2λ_y²)·exp(-d_x²/2λ_x²)`` grow with both λ at every point,
so a higher uncertainty level can only increase the clearance the MPC keeps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from sotif.errors import InputError
from sotif.planning.objects import PlanningObject, parse_level
from sotif.quantify.types import PESOTIF_CLASSES

# Characteristic (length L_x, width L_y) of each class's field, in metres. Person and traffic cone
# are Table II's; the rest keep the paper's ordering pedestrian > motorbike, vehicle > cone, sign.
CLASS_SIZES: Mapping[str, tuple[float, float]] = MappingProxyType({
    "person": (15.0, 1.5),
    "rider": (15.0, 1.5),
    "bike": (12.0, 1.0),
    "motor": (12.0, 1.0),
    "car": (12.0, 1.0),
    "bus": (12.0, 1.0),
    "truck": (12.0, 1.0),
    "train": (12.0, 1.0),
    "traffic_sign": (8.0, 0.5),
    "traffic_light": (8.0, 0.5),
    "traffic_cone": (8.0, 0.5),
})
assert set(CLASS_SIZES) == set(PESOTIF_CLASSES)


@dataclass(frozen=True)
class FieldConfig:
    """Parameters of eqs 6-12. ``intensity`` is k in ``a_c = k·λ_y²`` (cost units per m²)."""

    class_sizes: Mapping[str, tuple[float, float]] = field(default_factory=lambda: CLASS_SIZES)
    margin_x: float = 8.0         # U_x (Table II)
    margin_y: float = 1.0         # U_y (Table II)
    intensity: float = 2.0        # k
    shape: float = 1.0            # b_c, the same for every class
    road_weight: float = 50.0     # a_q
    road_threshold: float = 1.2   # D_a, m from the road edge to the CG

    def __post_init__(self) -> None:
        missing = set(PESOTIF_CLASSES) - set(self.class_sizes)
        if missing:
            raise InputError(f"field sizes missing for classes: {', '.join(sorted(missing))}")
        for name in ("margin_x", "margin_y", "road_threshold"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"field parameter {name} must be >= 0")
        for name in ("intensity", "road_weight"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"field parameter {name} must be > 0")
        # b_c < 1 makes eq 7 non-differentiable at the object, which the MPC's derivatives need.
        if not (math.isfinite(self.shape) and self.shape >= 1):
            raise InputError(f"field shape factor b_c must be >= 1, got {self.shape}")


def field_size(class_name: str, level, uncertainty_aware: bool = True,
               config: FieldConfig | None = None) -> tuple[float, float]:
    """Eqs 8-11: ``(λ_x, λ_y) = (L_x + E_x, L_y + E_y)`` for a class at an uncertainty level.

    PUADM (``uncertainty_aware``) expands to the person's size at medium level and by a further
    ``(U_x, U_y)`` at high level; MPC-YOLO (the baseline) uses the class's size whatever the level.
    """
    config = config or FieldConfig()
    if class_name not in config.class_sizes:
        raise InputError(f"no potential field for class {class_name!r}")
    level = parse_level(level)
    lx, ly = config.class_sizes[class_name]
    if not uncertainty_aware or level == 0:
        return lx, ly
    px, py = config.class_sizes["person"]
    ex, ey = px - lx, py - ly
    if level == 2:
        ex, ey = ex + config.margin_x, ey + config.margin_y
    return lx + ex, ly + ey


def field_amplitude(width: float, config: FieldConfig | None = None) -> float:
    """Eq 6's intensity ``a_c = k·λ_y²`` (see the module docstring for why it scales)."""
    config = config or FieldConfig()
    return config.intensity * width ** 2


def predicted_position(x, y, heading, speed, t, m=np):
    """Where an object at ``(x, y)`` moving at ``speed`` along ``heading`` is ``t`` seconds later."""
    return x + speed * m.cos(heading) * t, y + speed * m.sin(heading) * t


def object_field_exponent(dx, dy, heading, length, width, shape, m=np):
    """Eq 7: β for an ego position offset ``(dx, dy)`` from an object with heading θ."""
    along = dx * m.cos(heading) + dy * m.sin(heading)
    across = -dx * m.sin(heading) + dy * m.cos(heading)
    q = along ** 2 / (2 * length ** 2) + across ** 2 / (2 * width ** 2)
    return -(q ** shape)


def object_field_root(dx, dy, heading, length, width, shape, sqrt_amplitude, m=np):
    """√ of eq 6, ``√a_c·exp(β/2)``: the MPC's field residual (its square is eq 6 exactly)."""
    return sqrt_amplitude * m.exp(object_field_exponent(dx, dy, heading, length, width, shape, m) / 2)


def road_field_roots(y, right_edge, left_edge, config: FieldConfig, m=np):
    """√ of eq 12 for both road edges: ``√a_q·max(D_a - S, 0)`` with S the distance to each edge."""
    root = math.sqrt(config.road_weight)
    return (root * m.fmax(config.road_threshold - (y - right_edge), 0.0),
            root * m.fmax(config.road_threshold - (left_edge - y), 0.0))


@dataclass(frozen=True)
class Road:
    """A straight road along X of ``lanes`` lanes; the ego lane (index 0, the rightmost) is centred
    on Y = 0 and the others lie to its left. A paved ``shoulder`` (m) lies right of the ego lane:
    the road's right edge (eq 12) is the shoulder's outer edge, the ego lane's right line is
    :meth:`lane_line` ``(0)``."""

    lane_width: float = 3.5
    lanes: int = 2
    shoulder: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.lane_width, (int, float)) and math.isfinite(self.lane_width) and self.lane_width > 0):
            raise InputError(f"lane width must be > 0 m, got {self.lane_width!r}")
        if not (isinstance(self.lanes, int) and self.lanes >= 1):
            raise InputError(f"lane count must be a positive integer, got {self.lanes!r}")
        if not (isinstance(self.shoulder, (int, float)) and math.isfinite(self.shoulder) and self.shoulder >= 0):
            raise InputError(f"shoulder width must be >= 0 m, got {self.shoulder!r}")

    @property
    def right_edge(self) -> float:
        return -self.lane_width / 2 - self.shoulder

    @property
    def left_edge(self) -> float:
        return self.lane_line(self.lanes)

    def lane_line(self, index: int) -> float:
        """Y of lane line ``index``: 0 is the ego lane's right line, ``lanes`` the road's left edge."""
        return -self.lane_width / 2 + index * self.lane_width

    def lane_centre(self, lane: int = 0) -> float:
        return lane * self.lane_width


def potential_field(X, Y, objects: Sequence[PlanningObject], road: Road, uncertainty_aware: bool = True,
                    config: FieldConfig | None = None, t: float = 0.0) -> np.ndarray:
    """Eq 13, ``PF = PF_U + PF_R``, at ego positions ``(X, Y)`` (arrays broadcast), with each
    object moved ``t`` seconds along its course at its speed (the MPC's constant-velocity
    prediction)."""
    config = config or FieldConfig()
    X, Y = np.broadcast_arrays(np.asarray(X, dtype=float), np.asarray(Y, dtype=float))
    total = np.zeros(X.shape)
    for obj in objects:
        length, width = field_size(obj.class_name, obj.level, uncertainty_aware, config)
        ox, oy = predicted_position(obj.x, obj.y, obj.motion_heading, obj.speed, t)
        root = object_field_root(X - ox, Y - oy, obj.heading, length, width, config.shape,
                                 math.sqrt(field_amplitude(width, config)))
        total += root ** 2
    for root in road_field_roots(Y, road.right_edge, road.left_edge, config):
        total += root ** 2
    return total

"""The lateral clearance PUADM keeps from an object while it moves: d_req (docs/fidelity.md, Planning).

The paper's fields (eqs 6-13) are soft: a wider field pushes harder but nothing guarantees a gap,
so the clearance an object gets shrinks as it stands closer to the ego vehicle's path. d_req is
the gap (body to body, lateral, while the two overlap along the road) that the planner must keep
or else stop before the object:

    d_req = base(class') + margin(level) + n_σ · σ_y

- ``class'`` is the perceived class at low level and a person at medium or high level: an
  uncertain object may be the person it was mistaken for (the same reasoning as eqs 8-11, which
  expand an uncertain object's field to the person's).
- ``base`` is 0.5 m for a certain vulnerable road user (person, rider, bike, motor) and 0.3 m for
  a vehicle or road furniture (cones are meant to be passed close).
- ``margin`` is 0 at low level, U_y/2 at medium and U_y (Table II: 1 m) at high level, so an
  uncertain person-like object gets 1.5 m, the lateral distance many traffic codes require when
  passing a pedestrian or cyclist.
- ``n_σ · σ_y`` (n_σ = 2, a one-sided ≈ 98 % bound) covers the spread of the object's lateral
  position: the ensemble's box spread in the loop, 0 for scripted perception.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from sotif.errors import InputError
from sotif.planning.objects import parse_level
from sotif.quantify.types import PESOTIF_CLASSES

VULNERABLE_CLASSES = ("person", "rider", "bike", "motor")

# Half length (along its heading) and half width of each class's body, m: what d_req is measured
# from. A person is the scenario's worker disc (radius 0.3 m); the others are typical footprints.
BODY_HALF_SIZE: Mapping[str, tuple[float, float]] = MappingProxyType({
    "person": (0.3, 0.3), "rider": (0.9, 0.4), "bike": (0.9, 0.4), "motor": (1.1, 0.45),
    "car": (2.3, 0.9), "bus": (6.0, 1.3), "truck": (5.0, 1.25), "train": (10.0, 1.5),
    "traffic_sign": (0.2, 0.2), "traffic_light": (0.2, 0.2), "traffic_cone": (0.2, 0.2),
})
assert set(BODY_HALF_SIZE) == set(PESOTIF_CLASSES)


@dataclass(frozen=True)
class ClearanceConfig:
    """Parameters of d_req (m, and n_σ dimensionless); see the module docstring."""

    vulnerable_base: float = 0.5
    other_base: float = 0.3
    margin_y: float = 1.0          # U_y (Table II), the margin at high level
    sigma_factor: float = 2.0      # n_σ

    def __post_init__(self) -> None:
        for name in ("vulnerable_base", "other_base", "margin_y", "sigma_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value)
                                                                                       and value >= 0):
                raise InputError(f"clearance parameter {name} must be a number >= 0, got {value!r}")


def seen_as(class_name: str, level) -> str:
    """The class d_req is kept from: the perceived one at low level, a person at medium or high
    (an uncertain object may be the person it was mistaken for)."""
    return "person" if parse_level(level) > 0 else class_name


def body_half_size(class_name: str, level) -> tuple[float, float]:
    """(half length, half width) in metres of the body d_req is measured from (:func:`seen_as`)."""
    return BODY_HALF_SIZE[seen_as(class_name, level)]


def required_clearance(class_name: str, level, sigma_y: float = 0.0, config: ClearanceConfig | None = None) -> float:
    """d_req in metres for an object of ``class_name`` at eq 5's ``level`` whose lateral position
    has standard deviation ``sigma_y`` (m)."""
    config = config or ClearanceConfig()
    level = parse_level(level)
    if isinstance(sigma_y, bool) or not isinstance(sigma_y, numbers.Real) or not (math.isfinite(sigma_y)
                                                                                   and sigma_y >= 0):
        raise InputError(f"lateral σ of {class_name} must be a number >= 0 m, got {sigma_y!r}")
    base = config.vulnerable_base if seen_as(class_name, level) in VULNERABLE_CLASSES else config.other_base
    margin = (0.0, config.margin_y / 2, config.margin_y)[level]
    return base + margin + config.sigma_factor * float(sigma_y)

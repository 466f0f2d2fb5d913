"""What the planner consumes: one perceived object in road coordinates, with its uncertainty level.

Any perception source (the scripted cases, the ensemble in the loop) hands the planner a sequence
of :class:`PlanningObject`; everything about it is validated here, so that the planner itself never
sees a NaN position, a class it has no potential field for, or a level outside eq 5's three.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from sotif.errors import InputError
from sotif.quantify.types import LEVEL_NAMES, PESOTIF_CLASSES


def parse_level(level) -> int:
    """0/1/2 or ``"low"``/``"medium"``/``"high"`` (eq 5's levels) as 0/1/2."""
    if isinstance(level, str):
        if level in LEVEL_NAMES:
            return LEVEL_NAMES.index(level)
        raise InputError(f"unknown uncertainty level {level!r} (expected one of {', '.join(LEVEL_NAMES)})")
    if isinstance(level, bool) or not isinstance(level, numbers.Real) or level not in (0, 1, 2):
        raise InputError(f"unknown uncertainty level {level!r} (expected 0, 1, 2 or {', '.join(LEVEL_NAMES)})")
    return int(level)


FIELD_HEADING_SPEED_GATE_MPS = 4.0   # slower objects' fields lie along the lane (docs/fidelity.md)


def field_heading(direction: float, speed: float, lane_heading: float = 0.0,
                  gate_mps: float = FIELD_HEADING_SPEED_GATE_MPS) -> float:
    """The heading that orients eq 7's field for an object moving along ``direction`` (rad) at
    ``speed`` (m/s) whose direction is known to be consistent: its own above ``gate_mps``, else the
    lane's, so that a walking person's long field cannot swing across the lane."""
    return direction if speed > gate_mps else lane_heading


@dataclass(frozen=True)
class PlanningObject:
    """One object for the planner: class, position (m), heading (rad), speed (m/s), level.

    Position and heading are in the road frame (X along the road, Y to the left). ``heading``
    orients the object's field (eq 7); the object is predicted to move at ``speed`` along
    ``course`` (rad, the direction of its velocity; ``None``: along ``heading``) over the horizon,
    so that a person stepping into the lane is predicted to step in while the field stays along
    the lane. ``level`` is eq 5's uncertainty level (0 low, 1 medium, 2 high; names accepted);
    ``sigma_y`` (m) is the standard deviation of the lateral position, which widens d_req
    (:func:`sotif.planning.clearance.required_clearance`).
    """

    class_name: str
    x: float
    y: float
    heading: float = 0.0
    speed: float = 0.0
    level: int = 0
    track_id: int | None = None
    sigma_y: float = 0.0
    course: float | None = None

    def __post_init__(self) -> None:
        if self.class_name not in PESOTIF_CLASSES:
            raise InputError(
                f"unknown object class {self.class_name!r} (expected one of {', '.join(PESOTIF_CLASSES)})"
            )
        for name in ("x", "y", "heading", "speed", "sigma_y", "course"):
            value = getattr(self, name)
            if name == "course" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise InputError(f"object {self.class_name}: {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.speed < 0:
            raise InputError(f"object {self.class_name}: speed must be >= 0 (heading gives the direction), "
                             f"got {self.speed}")
        if self.sigma_y < 0:
            raise InputError(f"object {self.class_name}: lateral σ must be >= 0 m, got {self.sigma_y}")
        object.__setattr__(self, "level", parse_level(self.level))

    @property
    def motion_heading(self) -> float:
        """The direction the object is predicted to move in (``course``, else ``heading``)."""
        return self.heading if self.course is None else self.course

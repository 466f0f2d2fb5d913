"""The sanitation-worker scenario as a rendered world, for perception in the loop.

The planning frame of :mod:`sotif.scenario.sanitation` has the ego lane centred on Y = 0; the
synthetic world's road is centred on y = 0 with lanes counted from the right, so world y is
planning Y plus the ego lane's world centre. The worker walks as in Table II and changes posture
on a script, which is what makes the built-in ensemble uncertain (the paper's Fig. 5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from sotif.errors import InputError
from sotif.scenario.sanitation import SanitationScenario
from sotif.synth.triggers import Trigger
from sotif.synth.world import POSTURES, Actor, Road

# (start time s, posture): upright with the back to the vehicle, then bending and squatting over
# the work, as the tester did in the paper's videos.
DEFAULT_POSTURES: tuple[tuple[float, str], ...] = ((0.0, "back"), (0.6, "bending"), (1.2, "squatting"))

# Cones on the shoulder beyond the right road edge: a scene where "traffic cone" is plausible.
SHOULDER_CONES_X: tuple[float, ...] = (18.0, 26.0, 42.0, 50.0)


@dataclass(frozen=True)
class SanitationWorld:
    scenario: SanitationScenario = field(default_factory=SanitationScenario)
    postures: tuple[tuple[float, str], ...] = DEFAULT_POSTURES
    triggers: tuple[Trigger, ...] = ()
    shoulder_cones: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.postures or self.postures[0][0] > 0.0:
            raise InputError("the posture script must start at t = 0")
        times = [t for t, _ in self.postures]
        if times != sorted(times):
            raise InputError("posture script times must increase")
        for _, posture in self.postures:
            if posture not in POSTURES:
                raise InputError(f"unknown posture {posture!r}; expected one of {', '.join(POSTURES)}")

    @property
    def road(self) -> Road:
        return Road(lanes=2, lane_width=self.scenario.lane_width)

    @property
    def lane_offset(self) -> float:
        """World y of the planning frame's Y = 0 (the ego lane centre)."""
        return self.road.lane_centre(0)

    def posture_at(self, t: float) -> str:
        current = self.postures[0][1]
        for start, posture in self.postures:
            if t >= start:
                current = posture
        return current

    def actors(self, t: float) -> list[Actor]:
        wx, wy = self.scenario.worker_position(t)
        worker = Actor("person", float(wx), float(wy) + self.lane_offset, heading=0.0,
                       posture=self.posture_at(t), look="sanitation", ident=1)
        actors = [worker]
        if self.shoulder_cones:
            edge = -self.road.half_width - 0.6
            actors += [Actor("traffic_cone", x, edge, ident=10 + i) for i, x in enumerate(SHOULDER_CONES_X)]
        return actors

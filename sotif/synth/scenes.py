"""Random scenes for datasets: who stands where, in which posture, under which triggers.

A :class:`SceneProfile` is the distribution. ``train`` is the built-in ensemble's training world:
sanitation workers mostly upright, cones common, triggers mostly mild — so that low postures and
severe weather are rare there and the members must extrapolate on them (epistemic uncertainty,
the paper's phenomenon). ``test`` spreads postures and severities evenly, like a SOTIF test set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sotif.errors import InputError
from sotif.synth.triggers import TRIGGERS, Trigger
from sotif.synth.world import POSTURES, Actor, EgoPose, Road, Scene


@dataclass(frozen=True)
class SceneProfile:
    name: str
    clear_share: float                    # frames without any trigger
    second_trigger: float                 # chance that a triggered frame has a second trigger
    mild: tuple[float, float]             # severity range of most triggered frames
    severe: tuple[float, float]           # severity range of the rest
    severe_share: float
    worker_postures: dict[str, float]     # sanitation workers
    person_postures: dict[str, float]     # everybody else
    worker_share: float = 0.55            # frames with a sanitation worker on the road side
    cone_row_share: float = 0.6           # frames with a row of cones


PROFILES = {
    "train": SceneProfile(
        "train", clear_share=0.4, second_trigger=0.15, mild=(0.05, 0.5), severe=(0.5, 0.8), severe_share=0.1,
        worker_postures={"facing": 0.3, "sideways": 0.25, "back": 0.31, "bending": 0.08, "squatting": 0.03,
                         "sitting": 0.03},
        person_postures={"facing": 0.36, "sideways": 0.3, "back": 0.3, "bending": 0.025, "squatting": 0.01,
                         "sitting": 0.005},
    ),
    "test": SceneProfile(
        "test", clear_share=0.3, second_trigger=0.2, mild=(0.1, 1.0), severe=(0.1, 1.0), severe_share=0.0,
        worker_postures={p: 1.0 / len(POSTURES) for p in POSTURES},
        person_postures={"facing": 0.3, "sideways": 0.25, "back": 0.25, "bending": 0.1, "squatting": 0.05,
                         "sitting": 0.05},
    ),
}


def profile(name: str) -> SceneProfile:
    if name not in PROFILES:
        raise InputError(f"unknown scene profile {name!r}; choose from {', '.join(PROFILES)}")
    return PROFILES[name]


@dataclass
class _Occupancy:
    """Footprints already taken (x0, x1, y0, y1), so actors do not stand inside each other."""

    boxes: list[tuple[float, float, float, float]] = field(default_factory=list)

    def take(self, x: float, y: float, length: float, width: float, margin: float = 0.4) -> bool:
        box = (x - length / 2 - margin, x + length / 2 + margin, y - width / 2 - margin, y + width / 2 + margin)
        for b in self.boxes:
            if box[0] < b[1] and b[0] < box[1] and box[2] < b[3] and b[2] < box[3]:
                return False
        self.boxes.append(box)
        return True


def _choice(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def sample_triggers(rng: np.random.Generator, prof: SceneProfile,
                    fixed: Sequence[tuple[str, float | None]] | None = None) -> list[Trigger]:
    """The frame's triggers: ``fixed`` (name, severity or None = drawn) or the profile's mixture."""
    def severity() -> float:
        lo, hi = prof.severe if rng.random() < prof.severe_share else prof.mild
        return round(float(rng.uniform(lo, hi)), 3)

    if fixed is not None:
        return [Trigger(name, severity() if s is None else s) for name, s in fixed]
    if rng.random() < prof.clear_share:
        return []
    names = list(TRIGGERS)
    count = 2 if rng.random() < prof.second_trigger else 1
    picked = rng.choice(len(names), size=count, replace=False)
    return [Trigger(names[int(i)], severity()) for i in picked]


def sample_scene(rng: np.random.Generator, prof: SceneProfile) -> Scene:
    """One random road scene in front of an ego driving in the rightmost lane."""
    lanes = int(rng.choice([2, 3, 4], p=[0.6, 0.3, 0.1]))
    road = Road(lanes=lanes, lane_width=float(rng.uniform(3.25, 3.75)), sidewalk=float(rng.uniform(2.0, 4.0)))
    ego = EgoPose(0.0, road.lane_centre(0) + float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.03, 0.03)))
    taken = _Occupancy()
    taken.take(0.0, ego.y, 6.0, 2.0)
    actors: list[Actor] = []
    edge = road.half_width

    def add(actor: Actor, length: float, width: float) -> bool:
        if taken.take(actor.x, actor.y, length, width):
            actors.append(actor)
            return True
        return False

    same_direction = math.ceil(lanes / 2)
    for lane in range(lanes):
        heading = 0.0 if lane < same_direction else math.pi
        for _ in range(int(rng.poisson(0.9 if lane == 0 else 0.7))):
            cls = _choice(rng, {"car": 0.75, "truck": 0.13, "bus": 0.12})
            length = {"car": 4.5, "truck": 8.0, "bus": 11.0}[cls]
            x = float(rng.uniform(7.0, 80.0))
            y = road.lane_centre(lane) + float(rng.uniform(-0.4, 0.4))
            add(Actor(cls, x, y, heading + float(rng.normal(0, 0.03))), length, 2.5)
    if rng.random() < 0.2:  # a parked car at the kerb
        add(Actor("car", float(rng.uniform(8, 50)), -edge + 1.0, float(rng.normal(0, 0.05))), 4.5, 1.8)

    if rng.random() < prof.worker_share:
        for _ in range(1 + int(rng.random() < 0.25)):
            side = -1.0 if rng.random() < 0.8 else 1.0
            y = side * (edge - float(rng.uniform(-0.8, 1.6)))
            add(Actor("person", float(rng.uniform(6.0, 40.0)), y, float(rng.uniform(-math.pi, math.pi)),
                      posture=_choice(rng, prof.worker_postures), look="sanitation",
                      height=float(rng.uniform(1.6, 1.85))), 0.8, 0.8)
    for _ in range(int(rng.poisson(1.0))):
        side = -1.0 if rng.random() < 0.6 else 1.0
        if rng.random() < 0.15:
            y = float(rng.uniform(-edge, edge))          # crossing
        else:
            y = side * (edge + float(rng.uniform(0.5, max(0.6, road.sidewalk - 0.3))))
        add(Actor("person", float(rng.uniform(6.0, 40.0)), y, float(rng.uniform(-math.pi, math.pi)),
                  posture=_choice(rng, prof.person_postures), look="casual",
                  height=float(rng.uniform(1.5, 1.95))), 0.8, 0.8)

    if rng.random() < prof.cone_row_share:
        y = -edge + float(rng.uniform(0.2, 1.4)) if rng.random() < 0.7 else road.lane_centre(1) - road.lane_width / 2
        x = float(rng.uniform(6.0, 30.0))
        for _ in range(int(rng.integers(2, 8))):
            add(Actor("traffic_cone", x, y + float(rng.normal(0, 0.08))), 0.36, 0.36)
            x += float(rng.uniform(2.5, 6.0))
            if x > 36.0:
                break
    for _ in range(int(rng.poisson(0.4))):
        add(Actor("traffic_cone", float(rng.uniform(6, 35)), float(rng.uniform(-edge, edge))), 0.36, 0.36)
    for _ in range(int(rng.poisson(0.8))):
        side = -1.0 if rng.random() < 0.7 else 1.0
        add(Actor("traffic_sign", float(rng.uniform(8, 40)), side * (edge + float(rng.uniform(0.3, 1.5)))), 0.3, 0.8)
    if rng.random() < 0.3:
        side = -1.0 if rng.random() < 0.6 else 1.0
        add(Actor("traffic_light", float(rng.uniform(12, 45)), side * (edge + float(rng.uniform(0.3, 1.2)))), 0.4, 0.4)
    actors = [replace(a, ident=i) for i, a in enumerate(actors)]
    return Scene(actors, ego, road, seed=int(rng.integers(0, 2**31 - 1)))

"""Frame providers for the online loop: a scenario's synthetic world seen from the ego pose, or
recorded frames (a video or an image folder) replayed one per step."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from sotif.data.sources import FrameSource
from sotif.scenario.base import Scenario
from sotif.scenario.geometry import ego_pose, from_ego
from sotif.scenario.record import ActorState
from sotif.synth.camera import Camera
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.triggers import Trigger
from sotif.synth.world import EgoPose

# Low buildings (one band of windows) close to the road read as a bus to the built-in ensemble once
# the ego turns towards them while evading; taller, set-back fronts do not (docs/fidelity.md,
# "The annotated video and warning accuracy": bus false positives 0.021 → 0 per frame).
CLOSED_LOOP_BUILDINGS = {"building_heights": (9.0, 22.0), "building_setback": 4.0}


class SyntheticFrames:
    """Renders the scenario's world from where the ego vehicle actually is; keeps the last frame's
    labels for the ground truth."""

    def __init__(self, scenario: Scenario, camera: Camera, camera_ahead_m: float = 1.0,
                 triggers: Sequence[Trigger] = (), seed: int = 0, route_m: float = 400.0):
        self.scenario = scenario
        self.camera = camera
        self.camera_ahead_m = camera_ahead_m
        self.triggers = tuple(triggers)
        self.seed = seed
        # One backdrop for the whole run: the street must not change between frames.
        self.backdrop = Backdrop.random(np.random.default_rng(seed), scenario.world_road, -30.0, route_m,
                                        **CLOSED_LOOP_BUILDINGS)
        self.last_labels: list = []

    def __call__(self, step: int, t: float, state: np.ndarray) -> np.ndarray:
        x, y, heading = (float(v) for v in ego_pose(state))
        wx, wy = self.scenario.to_world(*from_ego(self.camera_ahead_m, 0.0, x, y, heading))
        image, self.last_labels = render_frame(self.camera, EgoPose(x=float(wx), y=float(wy), heading=heading),
                                               self.scenario.world_actors(t), self.triggers,
                                               seed=self.seed * 100_003 + step, backdrop=self.backdrop,
                                               road=self.scenario.world_road)
        return image

    def truth(self, t: float) -> list[ActorState]:
        """The actors' true states, with the box and key flag of their label in the last frame."""
        labels = {lab.ident: lab for lab in self.last_labels}
        return [replace(a, box=[float(v) for v in labels[a.ident].box], hard=bool(labels[a.ident].key))
                if a.ident in labels else a for a in self.scenario.actors(t)]


class RecordedFrames:
    """A video or an image folder, one frame per step, whatever the ego does (open loop)."""

    def __init__(self, path):
        self.source = FrameSource(path)
        self._frames = iter(self.source)

    def __len__(self) -> int:
        return len(self.source)

    def __call__(self, step: int, t: float, state: np.ndarray) -> np.ndarray | None:
        try:
            frame = next(self._frames)
        except StopIteration:
            return None
        return frame.image   # None for an unreadable image: the loop treats it as a lost frame

"""Frame providers for the online loop: the synthetic world seen from the ego pose, or recorded
frames (a video or an image folder) replayed one per step."""

from __future__ import annotations

import math

import numpy as np

from sotif.data.sources import FrameSource
from sotif.planning.vehicle import IPHI, IX, IY
from sotif.scenario.world import SanitationWorld
from sotif.synth.camera import Camera
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.world import EgoPose


class SyntheticFrames:
    """Renders the world from where the ego vehicle actually is; keeps the last frame's labels."""

    def __init__(self, world: SanitationWorld, camera: Camera, camera_ahead_m: float = 1.0, route_m: float = 400.0):
        self.world = world
        self.camera = camera
        self.camera_ahead_m = camera_ahead_m
        # One backdrop for the whole run: the street must not change between frames.
        self.backdrop = Backdrop.random(np.random.default_rng(world.seed), world.road, -30.0, route_m)
        self.last_labels: list = []

    def __call__(self, step: int, t: float, state: np.ndarray) -> np.ndarray:
        phi = float(state[IPHI])
        ego = EgoPose(x=float(state[IX]) + self.camera_ahead_m * math.cos(phi),
                      y=float(state[IY]) + self.world.lane_offset + self.camera_ahead_m * math.sin(phi), heading=phi)
        image, self.last_labels = render_frame(self.camera, ego, self.world.actors(t), self.world.triggers,
                                               seed=self.world.seed * 100_003 + step, backdrop=self.backdrop,
                                               road=self.world.road)
        return image

    def truth(self, t: float) -> dict:
        """What the logs keep as ground truth: the worker's planning-frame position and posture."""
        wx, wy = self.world.scenario.worker_position(t)
        worker = [lab for lab in self.last_labels if lab.ident == 1]
        return {"worker_x": float(wx), "worker_y": float(wy), "posture": self.world.posture_at(t),
                "worker_box": list(worker[0].box) if worker else None,
                "worker_key": bool(worker[0].key) if worker else None}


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

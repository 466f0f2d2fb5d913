"""The renderer against frames earlier renderers drew: a closed-loop scene of the benchmark (a fixed
backdrop, the ego at three places, one frame in rain) and three dataset frames (a fresh backdrop
each, sampled triggers), drawn by the renderer before its array-pass rewrite (commit 3b3c5f0); and
three frames of the closed loop's own world (the default scenario's street as the loop renders it,
the ego evading, an oncoming car, one frame in fog) and one of every vehicle class at several
headings at night, drawn by the renderer before the per-frame work was cut for issue 15 (commit
8bdb809).

Tolerance: at most 0.1 % of the pixels may differ, by at most 8 levels (a projected vertex that
rounds the other way moves one anti-aliased edge pixel: another CPU's last bit of a cosine can do
that); the labels must be equal. On the machine that drew them, the present renderer's frames are
equal to the 8bdb809 ones to the bit (docs/fidelity.md, "Renderer speed").
"""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sotif.planning.vehicle import IPHI, IX, IY
from sotif.runtime.frames import SyntheticFrames
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario
from sotif.synth.camera import Camera
from sotif.synth.dataset import frame_rng, sample_frame
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.scenes import profile, sample_scene
from sotif.synth.triggers import Trigger
from sotif.synth.world import VEHICLE_SIZE, Actor, EgoPose, Road

REFERENCE = Path(__file__).parent / "data" / "render_reference"
CAM = Camera().scaled(320, 192)
LOOP_FRAMES = [(0.0, 0, []), (7.3, 1, []), (15.0, 2, [Trigger("rain", 0.6)])]
# (scenario parameters, step, ego lateral offset m, heading rad, triggers) of the closed loop's own frames
CLOSED_LOOP_FRAMES = [({}, 0, 0.0, 0.0, []), ({"adjacent": "oncoming"}, 30, 0.8, 0.06, []),
                      ({"adjacent": "oncoming"}, 45, 0.5, -0.03, [Trigger("particulate", 0.6)])]
NAMES = ([f"loop{k}" for k in range(3)] + [f"dataset{k}" for k in range(3)]
         + [f"closedloop{k}" for k in range(3)] + ["vehicles0"])


def _vehicles():
    """Every vehicle class at three headings, near and far, on both sides of the road."""
    actors = [Actor(cls, 12.0 + 14.0 * k + 4.0 * i, (-1) ** k * (2.0 + 1.5 * i), heading=heading)
              for i, cls in enumerate(VEHICLE_SIZE) for k, heading in enumerate((0.0, 2.4, -1.1))]
    backdrop = Backdrop.random(np.random.default_rng(9), Road(), -20.0, 250.0)
    return render_frame(CAM, EgoPose(), actors, [Trigger("illumination", 0.7)], seed=5, backdrop=backdrop,
                        road=Road())


def _render(name: str):
    if name.startswith("loop"):
        scene = sample_scene(np.random.default_rng(3), profile("test"))
        backdrop = Backdrop.random(np.random.default_rng(4), scene.road, -20.0, 250.0)
        ahead, seed, triggers = LOOP_FRAMES[int(name[4:])]
        ego = dataclasses.replace(scene.ego, x=scene.ego.x + ahead)
        return render_frame(CAM, ego, scene.actors, triggers, seed=seed, backdrop=backdrop, road=scene.road)
    if name.startswith("closedloop"):
        params, step, lateral, heading, triggers = CLOSED_LOOP_FRAMES[int(name[10:])]
        scenario = build_scenario(DEFAULT_SCENARIO, params)
        frames = SyntheticFrames(scenario, CAM, triggers=triggers)
        state = scenario.initial_state()
        state[IX], state[IY], state[IPHI] = scenario.ego_speed * step * scenario.dt, lateral, heading
        image = frames(step, step * scenario.dt, state)
        return image, frames.last_labels
    if name == "vehicles0":
        return _vehicles()
    frame = sample_frame(CAM, profile("test"), frame_rng(7, int(name[7:])))
    return frame.image, frame.labels


@pytest.mark.parametrize("name", NAMES)
def test_frames_match_the_reference_renderer(name):
    image, labels = _render(name)
    reference = cv2.imread(str(REFERENCE / f"{name}.png"))
    difference = np.abs(image.astype(np.int16) - reference.astype(np.int16)).max(axis=-1)
    assert image.shape == reference.shape
    assert np.count_nonzero(difference) <= 0.001 * difference.size
    assert difference.max() <= 8
    expected = json.loads((REFERENCE / "labels.json").read_text(encoding="utf-8"))[name]
    assert json.loads(json.dumps([dataclasses.asdict(lab) for lab in labels])) == expected


def test_builtin_ensemble_map_on_the_reference_frames_holds():
    """What the frames look like to the built-in ensemble: its mAP50 on this renderer's frames is
    within 0.02 of its mAP50 on the reference renderers'."""
    from sotif.data.datasets import GroundTruthFrame
    from sotif.evaluation.coco import coco_map
    from sotif.perception.ensemble import Ensemble
    from sotif.quantify.types import PESOTIF_CLASSES

    expected = json.loads((REFERENCE / "labels.json").read_text(encoding="utf-8"))
    truth = [GroundTruthFrame(name, CAM.image_width, CAM.image_height,
                              np.array([lab["box"] for lab in expected[name]], dtype=np.float64).reshape(-1, 4),
                              np.array([lab["cls"] for lab in expected[name]], dtype=np.int64),
                              np.array([lab["key"] for lab in expected[name]], dtype=bool), name, "")
             for name in NAMES]
    with Ensemble.builtin() as ensemble:
        now = coco_map(truth, [ensemble(_render(name)[0]) for name in NAMES], PESOTIF_CLASSES)["mAP50"]
        before = coco_map(truth, [ensemble(cv2.imread(str(REFERENCE / f"{name}.png"))) for name in NAMES],
                          PESOTIF_CLASSES)["mAP50"]
    assert before > 0.1    # the ensemble does see these frames
    assert abs(now - before) <= 0.02

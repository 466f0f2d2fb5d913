"""The renderer against frames the one before its array-pass rewrite drew (commit 3b3c5f0): a
closed-loop scene (a fixed backdrop, the ego at three places, one frame in rain) and three dataset
frames (a fresh backdrop each, sampled triggers).

Tolerance: at most 0.1 % of the pixels may differ, by at most 8 levels (a projected vertex that
rounds the other way moves one anti-aliased edge pixel); the labels must be equal.
"""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sotif.synth.camera import Camera
from sotif.synth.dataset import frame_rng, sample_frame
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.scenes import profile, sample_scene
from sotif.synth.triggers import Trigger

REFERENCE = Path(__file__).parent / "data" / "render_reference"
CAM = Camera().scaled(320, 192)
LOOP_FRAMES = [(0.0, 0, []), (7.3, 1, []), (15.0, 2, [Trigger("rain", 0.6)])]


def _render(name: str):
    if name.startswith("loop"):
        scene = sample_scene(np.random.default_rng(3), profile("test"))
        backdrop = Backdrop.random(np.random.default_rng(4), scene.road, -20.0, 250.0)
        ahead, seed, triggers = LOOP_FRAMES[int(name[4:])]
        ego = dataclasses.replace(scene.ego, x=scene.ego.x + ahead)
        return render_frame(CAM, ego, scene.actors, triggers, seed=seed, backdrop=backdrop, road=scene.road)
    frame = sample_frame(CAM, profile("test"), frame_rng(7, int(name[7:])))
    return frame.image, frame.labels


@pytest.mark.parametrize("name", [f"loop{k}" for k in range(3)] + [f"dataset{k}" for k in range(3)])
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
    within 0.02 of its mAP50 on the reference renderer's."""
    from sotif.data.datasets import GroundTruthFrame
    from sotif.evaluation.coco import coco_map
    from sotif.perception.ensemble import Ensemble
    from sotif.quantify.types import PESOTIF_CLASSES

    names = [f"loop{k}" for k in range(3)] + [f"dataset{k}" for k in range(3)]
    expected = json.loads((REFERENCE / "labels.json").read_text(encoding="utf-8"))
    truth = [GroundTruthFrame(name, CAM.image_width, CAM.image_height,
                              np.array([lab["box"] for lab in expected[name]], dtype=np.float64).reshape(-1, 4),
                              np.array([lab["cls"] for lab in expected[name]], dtype=np.int64),
                              np.array([lab["key"] for lab in expected[name]], dtype=bool), name, "")
             for name in names]
    with Ensemble.builtin() as ensemble:
        now = coco_map(truth, [ensemble(_render(name)[0]) for name in names], PESOTIF_CLASSES)["mAP50"]
        before = coco_map(truth, [ensemble(cv2.imread(str(REFERENCE / f"{name}.png"))) for name in names],
                          PESOTIF_CLASSES)["mAP50"]
    assert before > 0.1    # the ensemble does see these frames
    assert abs(now - before) <= 0.02

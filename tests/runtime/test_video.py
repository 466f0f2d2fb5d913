"""The annotated video (sotif.runtime.video): upscaled, one label per track placed without
overlap, boxes coloured by level, the planned path on the road, HUD and bird's-eye strips."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np

from sotif.perception.render import LEVEL_COLOURS_BGR
from sotif.planning.field import Road
from sotif.runtime.video import MIN_WIDTH, VideoSetup, annotate, place_labels, track_label
from sotif.scenario.record import Plan, Step, SupervisorState, Tracks, TrackState, VehicleState
from sotif.synth.camera import Camera


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def test_labels_of_crowded_boxes_never_overlap_and_stay_in_the_frame():
    rng = np.random.default_rng(3)
    for _ in range(20):
        corners = rng.uniform([600, 200], [700, 300], size=(10, 2))
        boxes = [[x, y, x + rng.uniform(10, 60), y + rng.uniform(10, 80)] for x, y in corners]
        sizes = [(int(rng.integers(150, 300)), 22) for _ in boxes]
        spots = place_labels(boxes, sizes, 960, 576)
        for i, a in enumerate(spots):
            assert 0 <= a[0] and a[2] <= 960 and 0 <= a[1] and a[3] <= 576
            assert (a[2] - a[0], a[3] - a[1]) == sizes[i]
            assert not any(_overlap(a, b) for b in spots[i + 1:])


def test_a_label_with_room_sits_right_above_its_box():
    assert place_labels([[100, 100, 140, 160]], [(120, 20)], 960, 576) == [(100, 78, 220, 98)]


def track(ident: int, box, level: int, cls: str = "person") -> TrackState:
    return TrackState(id=ident, box=box, class_name=cls, confidence=0.7, entropy=1.7 if level == 2 else 0.3,
                      raw_entropy=1.5, level=level, detected=3, members=5, hits=4, misses=0, confirmed=True,
                      born=0.0, x=12.0, y=-1.0, vx=0.0, vy=0.0, range=12.3, lateral=-1.0)


def test_track_label_names_id_class_score_level_members_and_range():
    assert track_label(track(7, [0, 0, 1, 1], 2)) == "#7 person E* 1.70 high 3/5 12m"


def test_annotated_frame_is_upscaled_with_coloured_boxes_the_path_and_both_strips():
    camera = Camera().scaled(320, 192)
    image = np.full((192, 320, 3), 90, np.uint8)
    path = [[x, 0.0] for x in np.linspace(0.0, 30.0, 31)]   # straight ahead down the lane centre
    step = Step(t=1.0, tracks=Tracks([track(1, [200, 90, 215, 130], 2), track(2, [40, 95, 70, 115], 0, "car")]),
                state=SupervisorState("degraded", 10.0, None),
                plan=Plan("ok", None, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, {}, 0.0, path),
                vehicle=VehicleState(1.0, 12.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    setup = VideoSetup(camera, 1.0, Road(3.5, 2), uncertainty_aware=True)
    picture = annotate(step, image, setup, "puadm", "overall risk 0.60 ≥ 0.55")
    assert picture.shape[1] >= MIN_WIDTH
    scale = picture.shape[1] // 320
    hud = next(r for r in range(picture.shape[0]) if (picture[r] == 90).all())   # first row of the camera view
    view = picture[hud:hud + 192 * scale]
    assert view.shape[0] == 192 * scale and picture.shape[0] > hud + view.shape[0]   # the bird's-eye strip below
    assert (view[90 * scale + 20, 200 * scale] == LEVEL_COLOURS_BGR[2]).all()      # the high track's box edge
    assert (view[100 * scale, 40 * scale] == LEVEL_COLOURS_BGR[0]).all()
    (u, v), _ = camera.project(np.array([9.0, 0.0, 0.0]))   # 10 m ahead of the CG on the planned path
    colour = view[int(v * scale), int(u * scale)].astype(int)
    assert colour[0] > 200 and colour[2] < 60                # the path's blue, not the grey road


def test_run_video_is_at_least_960_wide_and_summary_has_warning_accuracy(person_model, tmp_path):
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "sotif", "run", "--models", str(person_model), "--out", str(out),
                           "--quiet", "--duration", "0.3"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    cap = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert cap.isOpened() and cap.get(cv2.CAP_PROP_FRAME_WIDTH) >= MIN_WIDTH
    accuracy = json.loads((out / "summary.json").read_text())["runs"]["puadm"]["warning_accuracy"]
    assert accuracy["frames"] == sum(accuracy[k] for k in ("true_positive", "false_positive", "false_negative",
                                                             "true_negative")) > 0

"""The closed-loop street (sotif.runtime.frames.CLOSED_LOOP_BUILDINGS): the same street a seed
gives a dataset frame, with taller buildings set further back, so an evading ego sees no "bus" in
a low building beside the road."""

from __future__ import annotations

import numpy as np

from sotif.runtime.frames import CLOSED_LOOP_BUILDINGS, SyntheticFrames
from sotif.scenario.registry import build_scenario
from sotif.synth.camera import Camera
from sotif.synth.render import Backdrop


def test_closed_loop_buildings_are_the_dataset_street_taller_and_set_back():
    scenario = build_scenario("sanitation-worker")
    frames = SyntheticFrames(scenario, Camera().scaled(320, 192), seed=5)
    dataset = Backdrop.random(np.random.default_rng(5), scenario.world_road, -30.0, 400.0)
    low, high = CLOSED_LOOP_BUILDINGS["building_heights"]
    setback = CLOSED_LOOP_BUILDINGS["building_setback"]
    assert len(frames.backdrop.buildings) == len(dataset.buildings) > 10
    for (x, y, length, depth, height, colour), (x0, y0, length0, depth0, _, colour0) in zip(
            frames.backdrop.buildings, dataset.buildings):
        assert (x, length, depth, colour) == (x0, length0, depth0, colour0)
        assert np.isclose(abs(y) - abs(y0), setback)
        assert low <= height <= high
    assert frames.backdrop.trees == dataset.trees and frames.backdrop.lamps == dataset.lamps

"""Traffic that leaves the forward camera's view, in the closed loop with the built-in ensemble:
the 24-point closed-loop sweep's three entries into the occupied adjacent lane (10 m/s, an
oncoming car) came from the car's young track, whose speed the 3 m/s prior held near standstill
while PUADM judged the lane; after the car has passed, its track is held out of view and predicted
until it is clear of the adjacent lane (docs/fidelity.md, tracking)."""

import pytest

from sotif.perception.ensemble import Ensemble
from sotif.planning.occupancy import OCCUPIED_DISTANCE_M
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import run_summary
from sotif.runtime.session import RunOptions, run_loop
from sotif.runtime.tracking import TrackerConfig
from sotif.scenario.registry import build_scenario

# The car passes the ego at about 2.6 s and is 10 m behind it by about 3.3 s.
POINTS = [{"y0": 0.6, "worker_lateral_speed": 0.0}, {"y0": 0.6, "worker_lateral_speed": 0.5},
          {"y0": 1.4, "worker_lateral_speed": 0.0}]


@pytest.fixture(scope="module")
def ensemble():
    return Ensemble.builtin()


def closed_loop(ensemble, path, point):
    scenario = build_scenario("sanitation-worker", {"ego_speed": 10.0, "adjacent": "oncoming", "duration": 4.0,
                                                    **point})
    with RunLog(path) as log:
        run_loop(ensemble, RunOptions(scenario=scenario, progress=False), log, "/puadm")
    return load_runs(path)["puadm"]


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS, ids=lambda p: f"y0={p['y0']},lateral={p['worker_lateral_speed']}")
def test_puadm_does_not_enter_the_occupied_lane_at_the_sweeps_three_points(ensemble, tmp_path, point):
    run = closed_loop(ensemble, tmp_path / "run.mcap", point)
    summary = run_summary(run)
    assert not summary["entered_occupied_lane"] and summary["lane_departure_m"] == 0.0
    assert not summary["collision"]
    # The car's track outlives the camera's view: held past max_misses, predicted to beside or
    # behind the ego's centre, and gone once it is clear of the adjacent lane. (How far behind
    # depends on the last in-view boxes: cut by the image's bottom corner, they bent the car's
    # velocity towards the lane line, and it is no longer traffic once predicted over it.)
    held = [(s.t, tr.x - s.vehicle.X) for s in run.steps for tr in s.tracks.tracks
            if tr.class_name == "car" and tr.y > 1.75 and tr.misses > TrackerConfig().max_misses]
    assert held and min(dx for _, dx in held) < 0.0
    assert all(dx > -OCCUPIED_DISTANCE_M - 3.0 for _, dx in held)

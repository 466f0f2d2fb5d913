"""The minimal-risk manoeuvre in the closed loop (built-in ensemble, supervisor on) at the points of
the 24-point closed-loop sweep it used to fail: the stop before a worker stepping in with an
oncoming car beside, the passes with the adjacent lane free that an emergency brake judged on
remembered positions turned into collisions, and a manoeuvre begun during an evasion."""

import numpy as np
import pytest

from sotif.perception.ensemble import Ensemble
from sotif.runtime.log import RunLog, load_runs
from sotif.runtime.report import run_summary
from sotif.runtime.risk import MINIMAL_RISK, MINIMAL_RISK_CONDITION
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.base import MIN_DURATION_S, SETTLED_S
from sotif.scenario.registry import build_scenario

STEPPING = {"worker_lateral_speed": 0.5}


def closed_loop(tmp_path_factory, **params):
    scenario = build_scenario("sanitation-worker", {**STEPPING, **params})
    path = tmp_path_factory.mktemp("manoeuvre") / "run.mcap"
    with RunLog(path) as log:
        run_loop(Ensemble.builtin(), RunOptions(scenario=scenario, progress=False), log, "/puadm")
    run = load_runs(path)["puadm"]
    return run, run_summary(run)


# The held brake stops the wheels; what the single-track model still moves by is its sideslip
# settling (lateral velocity and yaw rate decaying after a stop made while steering, which the
# plant's speed clip leaves alone): at y0 0.6, 10 m/s, 1.2 mm along the road and 4.6 cm across.
# A creep under a push (the issue saw 0.17 m/s) moves decimetres a second, and never settles.
SETTLING_M = 5e-3
SIDESLIP_M = 0.05


def held_from_standstill(run):
    """Speed and position from the step after the minimal-risk condition is entered."""
    still = next(k for k, s in enumerate(run.steps) if s.state.state == MINIMAL_RISK_CONDITION)
    return np.array([[s.vehicle.u, s.vehicle.X, s.vehicle.Y] for s in run.steps[still + 1:]])


@pytest.mark.slow
def test_stepping_in_beside_an_oncoming_car_it_stops_before_the_worker_in_lane_and_holds(tmp_path_factory):
    """Was the sweep's one collision: with the merged tracker the hand-over comes at 0.76 s, the
    track's sideways velocity stays behind the risk's gate, and judged at its predicted position
    the worker was not in the way of a comfortable stop at the lane's far side until 1.45 s, when
    even the emergency brake ended in it. Judged where the worker can have stepped to by then
    (``vru_lateral_speed``), the stop takes the emergency brake from the hand-over."""
    run, summary = closed_loop(tmp_path_factory, y0=1.4, ego_speed=15.0, adjacent="oncoming")
    assert not summary["collision"] and not summary["passed"]
    assert summary["stopped_before_m"] > 1.0
    assert not summary["entered_occupied_lane"] and summary["lane_departure_m"] == 0.0
    assert summary["final_lane"] == "ego"
    assert summary["final_inside_right_line_m"] > 0 and summary["final_inside_left_line_m"] > 0
    assert [t["to"] for t in summary["transitions"]][-2:] == [MINIMAL_RISK, MINIMAL_RISK_CONDITION]
    handover = next(t["t"] for t in summary["transitions"] if t["to"] == MINIMAL_RISK)
    early = np.array([s.plan.force for s in run.steps if s.state.state == MINIMAL_RISK and s.t <= handover + 0.2])
    assert early.min() < -9000.0 * 1.1                                 # beyond the service brake, at once
    held = held_from_standstill(run)
    assert held[:, 0].max() < 1e-3 and np.ptp(held[:, 1]) < SETTLING_M and np.ptp(held[:, 2]) < SETTLING_M


@pytest.mark.slow
@pytest.mark.parametrize(("y0", "ego_speed"), [(0.6, 15.0), (1.0, 10.0)])
def test_with_the_adjacent_lane_free_a_manoeuvre_begun_mid_evasion_does_not_steer_into_the_worker(
        tmp_path_factory, y0, ego_speed):
    """An emergency brake judged on remembered positions turned passes at y0 0.6 and 1.0, 15 m/s,
    into collisions: the manoeuvre steered back into the ego lane and braked hard as the worker
    stepped in. With the merged tracker no manoeuvre begins at y0 1.0, 15 m/s any more (PUADM passes
    nominal with d_req), so the second point is y0 1.0 at 10 m/s, where one begins during the
    evasion: both finish it in the adjacent lane, away from the worker."""
    run, summary = closed_loop(tmp_path_factory, y0=y0, ego_speed=ego_speed, adjacent="none")
    assert not summary["collision"]
    assert any(t["to"] == MINIMAL_RISK for t in summary["transitions"])   # the manoeuvre did take over
    assert summary["final_lane"] == "adjacent"
    assert summary["min_distance_m"] > 0.5


@pytest.mark.slow
def test_a_manoeuvre_begun_during_an_evasion_ends_inside_a_lane(tmp_path_factory):
    """It used to end straddling the left line (2.15 m over it), and with the merged tracker 0.25 m
    over the adjacent lane's right line, yawed: begun during PUADM's evasion into the free adjacent
    lane, the stops that stay clear of the worker's noisy tracks are short, and the steering law
    chased the far side of the band while the speed fell, turning the body instead of straightening
    it. Along a path that ends straight it stops inside that lane, before the worker who steps into
    the ego lane (docs/fidelity.md, "The manoeuvre's stop comes to rest straight")."""
    run, summary = closed_loop(tmp_path_factory, y0=0.6, ego_speed=10.0, adjacent="none")
    assert not summary["collision"] and summary["final_state"] == MINIMAL_RISK_CONDITION
    assert summary["final_lane"] == "adjacent"
    assert summary["final_inside_right_line_m"] > 0 and summary["final_inside_left_line_m"] > 0
    assert "inside the adjacent lane" in summary["verdict"]
    held = held_from_standstill(run)
    assert held[:, 0].max() < 1e-3 and np.ptp(held[:, 1]) < SETTLING_M and np.ptp(held[:, 2]) < SIDESLIP_M
    assert np.abs(np.diff(held[-10:, 1:], axis=0)).max() < 1e-6                # settled: nothing moves at the end


@pytest.mark.slow
def test_a_stop_begun_across_the_lane_line_rolls_on_to_rest_inside_the_free_lane_and_the_run_sees_it_through(
        tmp_path_factory):
    """y0 1.0, 10 m/s, free lane, worker standing: the manoeuvre takes over at 3.4 s with the body
    across the left line, 2.4 m short of the worker. A young duplicate of the worker's track, dropped
    as it left the camera's view beside the vehicle, was remembered moving on at its noise-made
    1.9 m/s across the free lane, so no stop there was clear: the emergency brake left the body
    0.46 m over the line, at rest. Forgotten (the tracker's drop of a young track outside the
    view), the stop rolls on into the free lane and rests inside it. It comes to rest after 5 s,
    when the fixed-length run would have ended with the vehicle still rolling; the run now ends
    SETTLED_S into the held standstill."""
    run, summary = closed_loop(tmp_path_factory, y0=1.0, ego_speed=10.0, adjacent="none", worker_lateral_speed=0.0)
    assert not summary["collision"] and summary["final_state"] == MINIMAL_RISK_CONDITION
    assert summary["final_lane"] == "adjacent"
    assert summary["final_inside_right_line_m"] > 0 and summary["final_inside_left_line_m"] > 0
    dt = run.info.dt
    still = next(s.t for s in run.steps if s.state.state == MINIMAL_RISK_CONDITION)
    end = len(run.steps) * dt
    assert still > MIN_DURATION_S and end - still == pytest.approx(SETTLED_S + dt, abs=dt)
    held = held_from_standstill(run)
    assert held[:, 0].max() < 1e-3 and np.ptp(held[:, 1]) < SETTLING_M and np.ptp(held[:, 2]) < SIDESLIP_M

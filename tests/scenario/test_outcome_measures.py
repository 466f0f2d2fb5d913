"""The outcome measures of every summary (README: Outcome measures) on hand-built runs, whose
numbers follow from the geometry: a pass, a stop, a collision, a lane departure with and without
a car in the adjacent lane, and an evasion that starts only after the pass."""

import math

import matplotlib.colors
import matplotlib.figure
import numpy as np
import pytest

from sotif.planning.clearance import required_clearance
from sotif.planning.vehicle import VehicleParams
from sotif.scenario import plots, record as run_record
from sotif.scenario.record import ActorState, Plan, RunInfo, RunRecord, Step, Tracks, TrackState, Truth, VehicleState
from sotif.scenario.sanitation import SanitationScenario
from sotif.scenario.summary import CLEARANCE_TOLERANCE_M, clearance_summary

VEHICLE = VehicleParams()
HALF_L, HALF_W = VEHICLE.length / 2, VEHICLE.width / 2
RADIUS = 0.3
DT = 0.05


def scenario(**overrides) -> SanitationScenario:
    """A worker standing still 20 m ahead, 1 m right of the lane centre; no cones."""
    values = dict(ego_speed=10.0, x0=20.0, y0=1.0, worker_speed=0.0, worker_radius=RADIUS, dt=DT, duration=4.0,
                  shoulder_cones=False)
    return SanitationScenario(**{**values, **overrides})


def record(sc: SanitationScenario, X, Y, u, case: int | None = 4) -> RunRecord:
    """A run along the given X, Y (m) and longitudinal speed u (m/s), heading along the road."""
    info = RunInfo("puadm", "realtime", sc.dt, sc.name, sc.params(), case=case)
    plan = Plan("ok", None, 0.0, 0.0, 0.2, 0.2, 0.3, 0.0, {}, 0.0, [])
    run = RunRecord("puadm", info)
    for k, (x, y, speed) in enumerate(zip(X, Y, u)):
        run.steps.append(Step(t=k * sc.dt, plan=plan, vehicle=VehicleState.of(k * sc.dt, [speed, 0, 0, 0, x, y])))
    return run


def straight(sc: SanitationScenario, y, speed: float = 10.0):
    n = sc.steps
    return np.arange(n) * DT * speed, np.broadcast_to(np.asarray(y, dtype=float), (n,)), np.full(n, speed)


def test_a_pass_keeping_the_required_gap():
    sc = scenario()
    s = clearance_summary(record(sc, *straight(sc, 0.8)), sc, VEHICLE)
    gap = 0.8 - (-1.0) - HALF_W - RADIUS
    assert s["passed"] is True and s["speed_at_pass_mps"] == 10.0
    assert s["min_lateral_clearance_m"] == pytest.approx(gap, abs=1e-4)
    # Case 4: a certain person, d_req 0.5 m; the gap is larger.
    assert s["required_clearance_m"] == required_clearance("person", 0) == 0.5 and s["clearance_met"] is True
    assert s["stopped_before_m"] is None and s["collision"] is False
    assert s["lane_departure_m"] == 0.0 and s["entered_occupied_lane"] is False   # 0.8 + 0.925 < 1.75
    assert s["pass_time_s"] == pytest.approx(2.0)


def test_the_same_pass_falls_short_of_a_high_level_d_req():
    sc = scenario()
    s = clearance_summary(record(sc, *straight(sc, 0.8), case=3), sc, VEHICLE)
    assert s["required_clearance_m"] == 1.5 and s["clearance_met"] is False and s["passed"] is True


def test_a_gap_short_of_d_req_by_less_than_the_tolerance_meets_it():
    sc = scenario()
    y = -1.0 + RADIUS + HALF_W + 0.5 - CLEARANCE_TOLERANCE_M / 2
    s = clearance_summary(record(sc, *straight(sc, y)), sc, VEHICLE)
    assert s["min_lateral_clearance_m"] < 0.5 and s["clearance_met"] is True


def test_a_stop_before_the_worker():
    sc = scenario(y0=0.0)
    n = sc.steps
    t = np.arange(n) * DT
    u = np.maximum(10.0 - 5.0 * t, 0.0)                   # 5 m/s² to a standstill after 2 s, at 10 m
    X = np.where(t < 2.0, 10.0 * t - 2.5 * t ** 2, 10.0)
    s = clearance_summary(record(sc, X, np.zeros(n), u), sc, VEHICLE)
    assert s["passed"] is False and s["speed_at_pass_mps"] is None and s["pass_time_s"] is None
    assert s["stopped_before_m"] == pytest.approx(20.0 - RADIUS - 10.0 - HALF_L, abs=1e-4)
    assert s["min_lateral_clearance_m"] is None and s["collision"] is False
    # Never alongside: the gap was never short of d_req, read at the closest approach.
    assert s["required_clearance_m"] == 0.5 and s["clearance_met"] is True
    assert s["min_distance_m"] == pytest.approx(s["stopped_before_m"], abs=1e-4)


def test_a_slow_ego_still_rolling_at_the_end_has_not_stopped():
    sc = scenario(duration=1.0)
    s = clearance_summary(record(sc, *straight(sc, 0.0, speed=2.0)), sc, VEHICLE)
    assert s["passed"] is False and s["stopped_before_m"] is None


def test_a_collision_is_contact_and_fails_the_clearance():
    sc = scenario(y0=0.5)
    s = clearance_summary(record(sc, *straight(sc, 0.0)), sc, VEHICLE)
    assert s["collision"] is True and s["min_distance_m"] == 0.0 and s["clearance_met"] is False
    assert s["min_lateral_clearance_m"] == pytest.approx(0.5 - HALF_W - RADIUS, abs=1e-4)
    assert s["passed"] is True     # it drove through


def test_contact_with_the_adjacent_car_is_a_collision():
    sc = scenario(adjacent="oncoming", adjacent_speed=10.0, adjacent_gap=20.0)   # meets the ego at X = 20
    s = clearance_summary(record(sc, *straight(sc, 3.5)), sc, VEHICLE)
    assert s["collision"] is True and s["entered_occupied_lane"] is True


@pytest.mark.parametrize("adjacent, occupied", [("none", False), ("oncoming", True)])
def test_a_lane_departure_with_and_without_a_car_in_the_adjacent_lane(adjacent, occupied):
    # Oncoming at 10 m/s from 40 m: it passes the ego (0.18 m body to body) at X = 20, t = 2 s, and
    # is within 3 s of closing while the ego is over the line.
    sc = scenario(adjacent=adjacent, adjacent_speed=10.0, adjacent_gap=20.0, duration=2.5)
    s = clearance_summary(record(sc, *straight(sc, 1.5)), sc, VEHICLE)
    assert s["lane_departure_m"] == pytest.approx(1.5 + HALF_W - 1.75, abs=1e-4)
    assert s["entered_occupied_lane"] is occupied and s["collision"] is False


def test_a_car_far_ahead_in_the_adjacent_lane_does_not_occupy_it():
    # The same direction at the ego's speed, 40 m ahead of it: 3 s of closing is 0 m, so beyond 10 m.
    sc = scenario(adjacent="same", adjacent_speed=10.0, adjacent_gap=20.0)
    s = clearance_summary(record(sc, *straight(sc, 1.5)), sc, VEHICLE)
    assert s["lane_departure_m"] > 0 and s["entered_occupied_lane"] is False


def test_the_body_turned_across_the_road_reaches_further():
    sc = scenario()
    X, Y, u = straight(sc, 1.0)
    run = record(sc, X, Y, u)
    for step in run.steps:
        step.vehicle.phi = 0.2
    s = clearance_summary(run, sc, VEHICLE)
    reach = HALF_L * math.sin(0.2) + HALF_W * math.cos(0.2)
    assert s["lane_departure_m"] == pytest.approx(1.0 + reach - 1.75, abs=1e-4)


@pytest.mark.parametrize("shoulder, departure", [(0.0, 1.5 + HALF_W - 1.75), (1.0, 0.0)])
def test_the_shoulder_is_road_to_the_right(shoulder, departure):
    sc = scenario(y0=-1.0, shoulder=shoulder)   # the worker left of the centre; the ego keeps right
    s = clearance_summary(record(sc, *straight(sc, -1.5)), sc, VEHICLE)
    assert s["lane_departure_m"] == pytest.approx(departure, abs=1e-4)


def test_an_evasion_after_the_pass_does_not_count():
    sc = scenario(y0=1.5)
    X, _, u = straight(sc, 0.0)
    Y = np.where(X > 25.0, 0.5, 0.0)    # swerves 5 m after drawing level with the worker
    s = clearance_summary(record(sc, X, Y, u), sc, VEHICLE)
    assert s["passed"] is True and s["max_lateral_offset_m"] == 0.5 and s["evasion_onset_s"] is None
    Y = np.where(X > 10.0, 0.5, 0.0)    # ... and before it, it does
    assert clearance_summary(record(sc, X, Y, u), sc, VEHICLE)["evasion_onset_s"] == pytest.approx(10.05 / 10.0,
                                                                                                      abs=DT)


def test_without_a_perception_reading_d_req_is_unknown():
    sc = scenario()
    s = clearance_summary(record(sc, *straight(sc, 0.8), case=None), sc, VEHICLE)
    assert s["required_clearance_m"] is None and s["clearance_met"] is None


def tracked_step(t: float, x: float, class_name: str | None, level: int = 0) -> Step:
    """A closed-loop step at ego X = ``x``: the worker's rendered box and, if ``class_name``, a
    track on it."""
    box = [100.0, 50.0, 120.0, 90.0]
    truth = Truth([ActorState(1, "person", 0.0, 0.0, box=box)])
    tracks = None
    if class_name is not None:
        tracks = Tracks([TrackState(1, box, class_name, 0.9, 1.0, 1.0, level, 5, 5, 3, 0, True, 0.0,
                                    0.0, 0.0, 0.0, 0.0, 10.0, 0.0)])
    plan = Plan("ok", None, 0.0, 0.0, 0.2, 0.2, 0.3, 0.0, {}, 0.0, [])
    return Step(t=t, plan=plan, vehicle=VehicleState.of(t, [10.0, 0, 0, 0, x, 0.8]), truth=truth, tracks=tracks)


def test_in_the_closed_loop_d_req_is_of_the_track_on_the_worker_at_the_pass():
    sc = scenario()
    info = RunInfo("baseline", "realtime", sc.dt, sc.name, sc.params())
    X = np.arange(sc.steps) * DT * 10.0
    run = RunRecord("baseline", info)
    for k, x in enumerate(X):
        # A certain traffic cone far off, an uncertain person nearer, then lost while alongside.
        reading = ("traffic_cone", 0) if x < 10.0 else ("person", 1) if x < 15.0 else (None, 0)
        run.steps.append(tracked_step(k * DT, x, *reading))
    s = clearance_summary(run, sc, VEHICLE)
    assert s["pass_time_s"] == pytest.approx(2.0)
    assert s["required_clearance_m"] == required_clearance("person", 1) == 1.0   # the latest track before the pass


def test_the_solver_timings_leave_out_the_steps_the_minimal_risk_manoeuvre_commanded():
    """The manoeuvre solves nothing (its plans' times are 0): counted, a run the manoeuvre took over
    early would report a solver median of 0 ms."""
    sc = scenario()
    run = record(sc, *straight(sc, 0.8))
    manoeuvre = Plan(run_record.MANOEUVRE_STATUS, None, -5000.0, 0.0, 0.0, 0.0, 0.0, math.nan, {}, 0.0, [])
    for step in run.steps[3:]:
        step.plan = manoeuvre
    s = clearance_summary(run, sc, VEHICLE)
    assert s["solve_ms_median"] == 0.2 and s["step_ms_median"] == 0.3
    assert len(run.plan_values("solve_ms")) == len(run.steps)
    assert len(run.plan_values("solve_ms", planned_only=True)) == 3
    for step in run.steps:
        step.plan = manoeuvre
    s = clearance_summary(run, sc, VEHICLE)
    assert s["solve_ms_median"] is None and s["step_ms_p99"] is None


def test_every_run_of_fig9_has_its_own_colour(tmp_path, monkeypatch):
    """Runs the planners' styles do not name each get a colour of their own: the demo's third run,
    "puadm-oncoming", was drawn in matplotlib's first colour, the baseline's blue."""
    figures = []

    class Kept(matplotlib.figure.Figure):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            figures.append(self)

    monkeypatch.setattr(plots, "Figure", Kept)
    sc = scenario()
    runs = {name: record(sc, *straight(sc, y)) for name, y in
            (("puadm", 0.8), ("baseline", 0.4), ("puadm-oncoming", 0.0), ("another", -0.2))}
    assert plots.plot_fig9(runs, sc, tmp_path / "fig9.png", "four runs").is_file()
    labels = ("PUADM", "MPC-YOLO (baseline)", "puadm-oncoming", "another")
    colours = {line.get_label(): matplotlib.colors.to_hex(line.get_color()) for line in figures[0].axes[0].get_lines()
               if line.get_label() in labels}
    assert len(colours) == 4 and len(set(colours.values())) == 4, colours
    assert colours["PUADM"] == matplotlib.colors.to_hex("tab:red")
    assert colours["MPC-YOLO (baseline)"] == matplotlib.colors.to_hex("tab:blue")

"""The sanitation worker's scenario space (issue #11): the worker's sideways step, the car in the
adjacent lane, the shoulder; what scripted perception and the rendered world make of them; and
every variable as an option of simulate, run and demo and a key of the config file, bad values
refused with one line."""

import json
import math

import pytest

from sotif.cli import build_parser, main, resolve_config
from sotif.config import Layer, resolve
from sotif.errors import InputError
from sotif.planning.vehicle import IX
from sotif.scenario.base import ScriptedPerception
from sotif.scenario.sanitation import ADJACENT, WORKER, SanitationScenario
from sotif.scenario.summary import CLEARANCE_TOLERANCE_M

VARIABLES = {"worker_lateral_speed": 0.5, "step_in_at": 0.4, "worker_stop_y": 0.2, "adjacent": "oncoming",
             "adjacent_speed": 12.0, "adjacent_gap": 25.0, "shoulder": 1.0}


def actor(sc, ident, t):
    return next((a for a in sc.actors(t) if a.ident == ident), None)


def test_the_worker_steps_towards_the_stop_from_step_in_at_and_stays_there():
    sc = SanitationScenario(worker_lateral_speed=0.5, step_in_at=0.4, worker_stop_y=0.2)
    # 0.8 m at 0.5 m/s: from 0.4 s to 2.0 s.
    for t, y in ((0.0, -1.0), (0.4, -1.0), (1.0, -0.7), (2.0, -0.2), (3.0, -0.2)):
        worker = actor(sc, WORKER, t)
        assert (worker.x, worker.y) == pytest.approx((30.0 + t, y))
    stepping, standing = actor(sc, WORKER, 1.0), actor(sc, WORKER, 2.5)
    assert stepping.speed == pytest.approx(math.hypot(1.0, 0.5))
    assert stepping.heading == pytest.approx(math.atan2(0.5, 1.0))
    assert (standing.speed, standing.heading) == (1.0, 0.0)
    # The heading and speed are the motion: one step ahead is where they point.
    later = actor(sc, WORKER, 1.1)
    assert (later.x - stepping.x, later.y - stepping.y) == pytest.approx(
        (0.1 * stepping.speed * math.cos(stepping.heading), 0.1 * stepping.speed * math.sin(stepping.heading)))


def test_without_a_sideways_speed_the_worker_walks_as_in_table_ii():
    sc = SanitationScenario(step_in_at=1.0, worker_stop_y=0.0)
    assert [actor(sc, WORKER, t).y for t in (0.0, 2.0, 4.0)] == [-1.0, -1.0, -1.0]


def test_a_stop_left_of_the_centre_is_crossed_to():
    sc = SanitationScenario(worker_lateral_speed=1.0, worker_stop_y=-1.0)
    assert actor(sc, WORKER, 1.0).y == pytest.approx(0.0) and actor(sc, WORKER, 5.0).y == pytest.approx(1.0)


@pytest.mark.parametrize("mode, heading, sign", [("same", 0.0, 1.0), ("oncoming", math.pi, -1.0)])
def test_the_adjacent_car_drives_on_the_adjacent_lane_centre(mode, heading, sign):
    sc = SanitationScenario(adjacent=mode, adjacent_speed=12.0, adjacent_gap=25.0)
    for t in (0.0, 1.5):
        car = actor(sc, ADJACENT, t)
        assert (car.cls, car.key, car.heading, car.speed) == ("car", False, heading, 12.0)
        assert (car.x, car.y) == pytest.approx((30.0 + 25.0 + sign * 12.0 * t, sc.road.lane_centre(1)))
    assert actor(SanitationScenario(), ADJACENT, 0.0) is None


def test_the_shoulder_widens_the_road_to_the_right_and_moves_the_cones_out():
    plain, wide = SanitationScenario(), SanitationScenario(shoulder=1.0)
    assert (plain.road.right_edge, wide.road.right_edge) == (-1.75, -2.75)
    assert wide.road.lane_line(0) == plain.road.lane_line(0) == -1.75 and wide.road.left_edge == 5.25
    cones = [a.y for sc in (plain, wide) for a in sc.actors(0.0) if a.cls == "traffic_cone"]
    assert set(cones) == {-2.35, -3.35}


def test_scripted_perception_reports_the_adjacent_car_as_a_certain_car():
    sc = SanitationScenario(adjacent="oncoming")
    source = ScriptedPerception(sc, sc.scripted_case(3).label)
    ego = sc.initial_state()
    objects = {o.track_id: o for o in source(1.0, ego)}
    assert set(objects) == {WORKER, ADJACENT}          # not the cones beyond the road edge
    car, worker = objects[ADJACENT], objects[WORKER]
    truth = actor(sc, ADJACENT, 1.0)
    assert (car.class_name, car.level, car.x, car.y, car.heading, car.speed) == (
        "car", 0, truth.x, truth.y, truth.heading, truth.speed)
    assert (worker.class_name, worker.level) == ("person", 2)   # the case's reading
    # Reported while it may still occupy the adjacent lane (up to 10 m behind the ego), then dropped.
    passed = ego.copy()
    passed[IX] = truth.x + 9.9
    assert ADJACENT in {o.track_id for o in source(1.0, passed)}
    passed[IX] = truth.x + 10.1
    assert ADJACENT not in {o.track_id for o in source(1.0, passed)}


def test_the_world_draws_the_adjacent_car():
    from sotif.runtime.frames import SyntheticFrames
    from sotif.synth.camera import Camera

    sc = SanitationScenario(adjacent="oncoming")
    frames = SyntheticFrames(sc, Camera().scaled(320, 192))
    frames(0, 1.0, sc.initial_state())
    car = next(a for a in frames.truth(1.0) if a.ident == ADJACENT)
    assert car.cls == "car" and car.box is not None and car.box[2] - car.box[0] > 5


def test_the_scripted_run_of_a_step_in_reports_the_measures(tmp_path):
    out = tmp_path / "step-in"
    assert main(["simulate", "sanitation-worker", "--case", "4", "--planner", "both", "--out", str(out),
                 "--worker-lateral-speed", "0.5", "--adjacent", "oncoming", "--duration", "3"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert {k: summary["scenario"][k] for k in ("worker_lateral_speed", "adjacent")} == {
        "worker_lateral_speed": 0.5, "adjacent": "oncoming"}
    for planner in ("baseline", "puadm"):
        s = summary[planner]
        assert s["required_clearance_m"] == 0.5                   # a certain person
        gap = s["min_lateral_clearance_m"]
        assert s["clearance_met"] is (not s["collision"] and (gap is None or gap >= 0.5 - CLEARANCE_TOLERANCE_M))
        assert (s["speed_at_pass_mps"] is None) is (s["pass_time_s"] is None)
        assert not (s["passed"] and s["stopped_before_m"] is not None)


FLAGS = [arg for name, value in VARIABLES.items() for arg in (f"--{name.replace('_', '-')}", str(value))]


@pytest.mark.parametrize("command", [["simulate", "sanitation-worker", "--case", "1"], ["run"], ["demo"]])
def test_every_variable_is_an_option_of_the_same_name(command):
    a = build_parser().parse_args(command + ["--out", "unused"] + FLAGS)
    params = resolve_config(a, use_manifest=False).config.scenario.params
    assert {name: getattr(params, name) for name in VARIABLES} == VARIABLES


def test_every_variable_is_a_config_key(tmp_path):
    params = resolve([Layer("run.toml", {"scenario": VARIABLES})], use_manifest=False).config.scenario.params
    assert {name: getattr(params, name) for name in VARIABLES} == VARIABLES
    assert params.road.right_edge == -2.75


BAD = [("--worker-lateral-speed", "-0.5", "worker_lateral_speed"), ("--step-in-at", "-1", "step_in_at"),
       ("--worker-stop-y", "1.6", "off the road"), ("--worker-stop-y", "-5.1", "off the road"),
       ("--adjacent", "sideways", "adjacent"), ("--adjacent-speed", "-3", "adjacent_speed"),
       ("--adjacent-gap", "inf", "adjacent_gap"), ("--shoulder", "-0.5", "shoulder")]


@pytest.mark.parametrize("command", [["simulate", "sanitation-worker", "--case", "1"], ["run"], ["demo"]])
@pytest.mark.parametrize("flag, value, named", BAD)
def test_a_bad_value_exits_2_with_one_line(command, flag, value, named, tmp_path, capsys):
    try:
        rc = main(command + ["--out", str(tmp_path / "o"), flag, value])
    except SystemExit as exc:   # argparse's own: an unknown mode
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err and named in err
    assert not (tmp_path / "o").exists()


def test_a_bad_value_in_the_config_file_names_its_key(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[scenario]\nadjacent = "left"\n')
    with pytest.raises(InputError, match=r"run\.toml: scenario: unknown adjacent mode 'left'"):
        resolve([Layer(str(path), {"scenario": {"adjacent": "left"}})], use_manifest=False)
    assert main(["simulate", "sanitation-worker", "--case", "1", "--config", str(path),
                 "--out", str(tmp_path / "o")]) == 2


def test_a_wider_shoulder_lets_the_stop_lie_further_right():
    with pytest.raises(InputError, match="off the road"):
        SanitationScenario(worker_stop_y=2.0)
    assert SanitationScenario(worker_stop_y=2.0, shoulder=1.0).worker_stop_y == 2.0
    away = SanitationScenario(worker_stop_y=2.0, shoulder=1.0, worker_lateral_speed=1.0)
    assert away.worker_position(3.0)[1] == pytest.approx(-2.0)

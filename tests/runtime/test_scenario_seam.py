"""A second scenario, registered here only, through the code paths `sotif simulate` and `sotif run`
use: the scenario seam needs nothing outside this module."""

import json
from dataclasses import dataclass
from typing import ClassVar

import pytest

from sotif.cli import main
from sotif.errors import InputError
from sotif.runtime.log import SCHEMAS, VIEW_SCHEMAS, load_runs, read_log, split_topic
from sotif.runtime.report import run_summary
from sotif.scenario.base import LaneScenario, ScriptedCase
from sotif.scenario.experiment import run_experiment
from sotif.scenario.record import ActorState
from sotif.scenario.registry import build_scenario, register, scenario_names, scenario_params
from sotif.scenario.summary import track_on

CONE = 1


@register
@dataclass(frozen=True)
class StaticCone(LaneScenario):
    """A traffic cone standing in the ego lane, a little right of its centre."""

    name: ClassVar[str] = "static-cone"
    title: ClassVar[str] = "a cone in the lane"

    ego_speed: float = 10.0
    cone_x: float = 25.0          # ahead of the ego CG at t = 0, m
    cone_y: float = -0.6          # left of the lane centre, m
    lane_width: float = 3.5
    dt: float = 0.033
    duration: float = 4.0

    def actors(self, t):
        return [ActorState(CONE, "traffic_cone", self.cone_x, self.cone_y, radius=0.18, key=True, name="cone")]

    @property
    def case_numbers(self):
        return (1,)

    def scripted_case(self, number):
        if number != 1:
            raise InputError(f"unknown case {number!r} (expected 1)")
        return ScriptedCase(1, "a cone in the lane, high entropy", lambda t, actor: ("traffic_cone", 2),
                            summary={"number": 1})


def test_the_registry_builds_it_from_a_name_and_parameters():
    assert {"sanitation-worker", "static-cone"} <= set(scenario_names())
    assert scenario_params("static-cone")["cone_x"] == 25.0
    assert build_scenario("static-cone", {"cone_x": 30}).cone_x == 30.0
    with pytest.raises(InputError, match="speed_of_light"):
        build_scenario("static-cone", {"speed_of_light": 3e8})
    with pytest.raises(InputError, match="cone_x"):
        build_scenario("static-cone", {"cone_x": float("nan")})
    with pytest.raises(InputError, match="unknown scenario"):
        build_scenario("static-kone")


def test_simulate_runs_the_scripted_case_and_puadm_clears_the_cone(tmp_path):
    summary = run_experiment(build_scenario("static-cone"), 1, ("baseline", "puadm"), tmp_path / "cone")
    assert json.loads((tmp_path / "cone" / "summary.json").read_text())["scenario"]["cone_x"] == 25.0
    assert (tmp_path / "cone" / summary["figure"]).stat().st_size > 10_000
    baseline, puadm = summary["baseline"], summary["puadm"]
    assert puadm["steps"] == 122 and puadm["fallback_steps"] == 0
    assert puadm["pass_time_s"] is not None                     # it got past the cone
    assert not puadm["collision"] and puadm["min_distance_m"] > 0.5 and puadm["max_lateral_offset_m"] > 1.0
    # A cone's own field is small: only the uncertainty-aware one makes room for it.
    assert baseline["collision"] and baseline["max_lateral_offset_m"] < puadm["max_lateral_offset_m"]


def test_sotif_simulate_offers_it_with_its_cases_and_parameters(tmp_path, capsys):
    out = tmp_path / "simulated"
    assert main(["simulate", "static-cone", "--case", "1", "--planner", "puadm", "--cone-x", "20",
                 "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == {"puadm"} and not printed["puadm"]["collision"]
    assert json.loads((out / "summary.json").read_text())["scenario"]["cone_x"] == 20.0
    assert json.loads((out / "config.json").read_text())["scenario"]["name"] == "static-cone"
    with pytest.raises(SystemExit) as refused:   # argparse: a case the scenario does not script
        main(["simulate", "static-cone", "--case", "2", "--out", str(tmp_path / "bad")])
    assert refused.value.code == 2


def test_run_puts_the_ensemble_in_the_loop_and_the_report_reads_it(tmp_path):
    """`sotif run --scenario static-cone` with the built-in ensemble: at 10 m/s for 3 s the vehicle
    would reach the cone unless the loop reacts to what the camera shows."""
    out = tmp_path / "run"
    assert main(["run", "--scenario", "static-cone", "--out", str(out), "--quiet", "--duration", "3"]) == 0
    run = load_runs(out / "run.mcap")["puadm"]
    assert run.info.scenario == "static-cone" and len(run) == 91
    truth = run.steps[0].truth.actors
    assert [(a.ident, a.cls, a.key) for a in truth] == [(CONE, "traffic_cone", True)] and truth[0].box
    tracked = [track_on(step, CONE) for step in run.steps]
    assert sum(tr is not None for tr in tracked) > len(run) // 2          # perception found the cone
    summary = json.loads((out / "summary.json").read_text())["runs"]["puadm"]
    assert summary == json.loads(json.dumps(run_summary(run)))           # what `sotif replay` rebuilds
    assert not summary["collision"] and summary["transitions"]
    assert "worker_entropy_by_posture" not in summary
    html = (out / "report.html").read_text()
    assert "The cone&#x27;s SOTIF entropy" in html and "worker" not in html
    assert {split_topic(topic)[1] for topic, _, _ in read_log(out / "run.mcap")} == set(SCHEMAS) | set(VIEW_SCHEMAS)
    assert main(["replay", str(out / "run.mcap"), "--out", str(tmp_path / "replayed")]) == 0
    replayed = json.loads((tmp_path / "replayed" / "summary.json").read_text())["runs"]["puadm"]
    assert replayed == summary

"""The online loop with its plant over CAN: the same run as in process, interface faults as run-record
faults that end in the minimal-risk manoeuvre, and every frame in the run log.

The plant runs in its own process in lock-step, and the stage budgets are relaxed (as in
test_loop.py), so nothing here depends on the machine's load: neither the trajectory nor the period
of any event.
"""

import numpy as np
import pytest

from sotif.perception.ensemble import Ensemble
from sotif.planning.vehicle import IU, IX, IY
from sotif.runtime.faults import Fault
from sotif.runtime.log import RunLog, load_runs, read_log
from sotif.runtime.loop import Budgets, LoopConfig
from sotif.runtime.plant import PlantSetup
from sotif.runtime.risk import MANOEUVRING, MINIMAL_RISK, RiskConfig, RiskTerms, Supervisor
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.record import CanFrame
from sotif.scenario.sanitation import SanitationScenario
from sotif.sil import InterfaceFault

RELAXED = dict(render_ms=1e4, perception_ms=1e4, tracking_ms=1e4, planning_ms=1e4, member_deadline_ms=1e4)
OVER_CAN = PlantSetup(kind="can")
# Quantisation's share of the difference (u, X, Y): the DBC's half-step, 5 mm/s and 5 mm, plus what
# the commands' own quantisation adds over the run.
TOLERANCE = {IU: 0.01, IX: 0.01, IY: 0.01}


def run(model, tmp_path, plant=OVER_CAN, faults=(), duration=2.5, risk=RiskConfig()):
    path = tmp_path / f"{plant.kind}.mcap"
    options = RunOptions(scenario=SanitationScenario(duration=duration), plant=plant,
                         faults=tuple(Fault.parse(f) for f in faults),
                         loop=LoopConfig(risk=risk, budgets=Budgets(**RELAXED)), progress=False)
    with RunLog(path) as log:
        summary = run_loop(Ensemble.from_paths([model] * 3), options, log, "/puadm")
    return summary, path


def test_the_closed_loop_over_the_bus_stays_within_quantisation_of_the_in_process_plant(person_model, tmp_path):
    """Measured: |ΔX| ≤ 5.0 mm, |ΔY| ≤ 4.8 mm, |Δu| ≤ 5.5 mm/s over the 76 steps (PUADM's 0.34 m
    swerve around the person the model reports ahead): the DBC's half-step (5 mm, 5 mm/s) and what
    the 1 N / 1e-4 rad command quantisation adds. No period of delay: the plant applies each command
    in the period it was sent for."""
    in_process, _ = run(person_model, tmp_path, plant=PlantSetup())
    over_can, _ = run(person_model, tmp_path)
    a = np.array([s.state for s in in_process.steps])
    b = np.array([s.state for s in over_can.steps])
    # It did swerve (0.23 m; 0.34 m before issue #11, when the noisy heading of the ranged box turned
    # the person's field across the lane).
    assert len(a) == len(b) == 76 and np.abs(a[:, IY]).max() > 0.1
    for index, tolerance in TOLERANCE.items():
        assert np.abs(a[:, index] - b[:, index]).max() <= tolerance, index
    assert [s.state_name for s in in_process.steps] == [s.state_name for s in over_can.steps]
    assert not any(s.faults for s in over_can.steps)
    # The loop planned from what the bus carried: positions on the DBC's 1 cm grid.
    np.testing.assert_allclose(b[:, [IX, IY]] * 100, np.round(b[:, [IX, IY]] * 100), atol=1e-6)


def test_every_frame_is_a_typed_message_of_the_log_and_the_loop_uses_only_what_it_received(person_model, tmp_path):
    from mcap.reader import make_reader

    from sotif.cli import main

    summary, path = run(person_model, tmp_path, duration=0.5)
    record = load_runs(path)["puadm"]
    assert len(record.steps) == len(summary.steps) == 16
    assert all(isinstance(f, CanFrame) for f in record.can_frames)
    assert [f for s in summary.steps for f in s.can_frames] == record.can_frames     # every one, in order
    for k, (step, following) in enumerate(zip(record.steps, record.steps[1:])):
        frames = [f for f in record.can_frames if f.period == k]
        (command,) = [f for f in frames if f.direction == "tx"]
        assert command.name == "SOTIF_Actuation" and command.checksum_ok and len(command.data) == 16
        assert command.signals["ForceRequest"] == round(step.plan.force)
        replies = {f.name: f.signals for f in frames if f.direction == "rx"}
        assert set(replies) == {"SOTIF_VehicleMotion", "SOTIF_VehiclePose", "SOTIF_VehicleStatus"}
        # The state planned from next is the one the plant reported, decoded: nothing else.
        pose, motion = replies["SOTIF_VehiclePose"], replies["SOTIF_VehicleMotion"]
        assert (following.vehicle.X, following.vehicle.Y) == (pose["PositionX"], pose["PositionY"])
        assert following.vehicle.u == motion["LongitudinalVelocity"]
    with open(path, "rb") as f:
        summary_records = make_reader(f).get_summary()
    titles = {c.topic: summary_records.schemas[c.schema_id].name for c in summary_records.channels.values()}
    assert titles["/puadm/can/frames"] == "sotif.CanFrame"
    assert main(["replay", str(path), "--out", str(tmp_path / "replayed")]) == 0
    assert (tmp_path / "replayed" / "report.html").is_file()


def interface_faults(summary) -> dict[int, set[str]]:
    out: dict[int, set[str]] = {}
    for k, step in enumerate(summary.steps):
        for fault in step.faults:
            assert fault.fault == "interface" and fault.stage == "plant"
            out.setdefault(k, set()).add(fault.detail)
    return out


def minimal_risk_from(summary) -> int:
    (k,) = [k for k, s in enumerate(summary.steps) if s.transition is not None and s.transition.target == MINIMAL_RISK]
    assert all(s.state_name in MANOEUVRING for s in summary.steps[k:])   # the manoeuvre, then its end state
    return k


# fault -> (interface faults by step, the step of the minimal-risk manoeuvre, its reason, the supervisor's
# rule). Each is detected in the period it hits (as docs/sil.md says: a late state one period later); the
# supervisor's decision of the next step is the first to count it.
FAULTS = {
    "can_freeze@5-14": ({k: {"frozen_counter"} for k in range(5, 15)}, 15, "10 faulty steps", RiskConfig()),
    "can_checksum@5-14": ({k: {"bad_checksum"} for k in range(5, 15)}, 15, "10 faulty steps", RiskConfig()),
    # Three periods without a frame: the interface is lost (plant_dead), not merely noisy.
    "can_drop@5-7": ({5: {"lost"}, 6: {"lost"}, 7: {"lost", "plant_dead"}}, 8, "vehicle not under command",
                     RiskConfig()),
    "can_delay@5-7": ({5: {"lost"}, 6: {"lost", "late"}, 7: {"lost", "late"}, 8: {"late"}}, 9, "4 faulty steps",
                      RiskConfig(faults_for_minimal_risk=4)),
    # Stale commands: the plant holds them twice, then brakes to standstill on its own.
    "can_checksum@5-200:command": ({5: {"command_stale"}, 6: {"command_stale"}, 7: {"plant_safe_stop"}}, 8,
                                   "vehicle not under command", RiskConfig()),
    "can_freeze@5-200:command": ({5: {"command_stale"}, 6: {"command_stale"}, 7: {"plant_safe_stop"}}, 8,
                                 "vehicle not under command", RiskConfig()),
}


@pytest.mark.parametrize("spec", list(FAULTS))
def test_an_interface_fault_is_detected_in_its_period_logged_and_ends_braked_to_standstill(person_model, tmp_path,
                                                                                           spec):
    expected, mrm, reason, risk = FAULTS[spec]
    summary, path = run(person_model, tmp_path, faults=[spec], duration=6.0, risk=risk)   # a 3 m/s² stop
    assert interface_faults(summary) == expected
    assert minimal_risk_from(summary) == mrm and reason in summary.steps[mrm].transition.reason
    dt = summary.steps[1].t
    logged = [(round(t / dt), m["detail"]) for topic, t, m in read_log(path)
              if topic == "/puadm/events" and m.get("fault") == "interface"]
    assert sorted(logged) == sorted((k, kind) for k, kinds in expected.items() for kind in kinds)
    assert all(m["message"].startswith("CAN ") and m["stage"] == "plant" for topic, _, m in read_log(path)
               if topic == "/puadm/events" and m["kind"] == "fault")
    u = np.array([s.state[IU] for s in summary.steps])
    assert u[mrm] > 10.0 and u[-1] == 0.0                      # braked from speed to standstill


def test_a_killed_plant_is_dead_in_its_period_and_the_loop_stops_commanding_it(person_model, tmp_path):
    summary, _ = run(person_model, tmp_path, faults=["plant_kill@5"], duration=1.0)
    faults = interface_faults(summary)
    assert faults[5] == {"plant_dead", "lost"} and all(faults[k] == {"lost"} for k in range(6, len(summary.steps)))
    assert minimal_risk_from(summary) == 6
    assert "plant process exited" in summary.steps[6].transition.reason
    # Nobody reports the vehicle any more: the loop holds the last state it got and commands braking.
    states = np.array([s.state for s in summary.steps[5:]])
    assert (states == states[0]).all() and summary.steps[-1].plan.F_xT < 0


def test_interface_faults_parse_through_the_loops_grammar():
    assert Fault.parse("can_drop@5-6") == InterfaceFault("can_drop", 5, 6, "state")
    assert Fault.parse("can_freeze@4:command") == InterfaceFault("can_freeze", 4, 4, "command")
    assert Fault.parse("member_raise@3:1") == Fault("member_raise", 3, 3, member=1)
    with pytest.raises(ValueError, match="KIND one of member_raise.*can_drop.*plant_kill"):
        Fault.parse("can_unplug@5")


@pytest.mark.parametrize("plant,faults,message", [
    (PlantSetup(), ["can_drop@5"], "can_drop@5 acts on the CAN interface: it needs --plant can"),
    (PlantSetup(kind="can", channel="sil0"), ["plant_kill@5"], "leave out --bus and --channel"),
])
def test_interface_faults_need_the_plant_they_act_on(plant, faults, message):
    with pytest.raises(ValueError, match=message):
        RunOptions(plant=plant, faults=tuple(Fault.parse(f) for f in faults))


def test_the_in_process_plant_stays_the_default():
    assert RunOptions().plant == PlantSetup() and PlantSetup().kind == "model"


def test_an_urgent_fault_is_the_minimal_risk_manoeuvre_at_once():
    supervisor = Supervisor(15.0)
    assert supervisor.step(0.0, RiskTerms(), ["CAN lost: ..."]) is None          # one fault: counted, no more
    transition = supervisor.step(0.033, RiskTerms(), ["CAN plant_dead: gone"], urgent=["CAN plant_dead: gone"])
    assert transition.target == MINIMAL_RISK and "CAN plant_dead: gone" in transition.reason
    assert supervisor.target_speed() == 0.0

"""Each interface fault: how many periods until it is detected, the event, and the final state.

The plant runs in its own process, in lock-step, so the period of each event does not depend on
the machine's load. The controller's reaction stands in for the loop's minimal-risk manoeuvre:
from the first event on it commands braking in lane.
"""

import time

import numpy as np
import pytest
from sil_helpers import X0

from sotif.errors import InputError
from sotif.planning.vehicle import IU, VehicleParams
from sotif.sil import CanPlant, InterfaceFault, PlantMode, PlantProcess
from sotif.sil.bus import open_bus
from sotif.sil.dbc import STATE_MESSAGES, VehicleDbc

CRUISE = np.array([300.0, 0.0])
BRAKE = np.array([-VehicleParams().mass * 6.0, 0.0])      # the loop's minimal-risk manoeuvre, stand-in
REPLY_TIMEOUT_S = 0.5
START = 5


def run(plant: CanPlant, periods: int, react: bool = True):
    """Drive ``periods`` periods; brake from the period after the first event if ``react``."""
    x, events, reacting = X0.copy(), [], False
    for _ in range(periods):
        x = plant.step(x, BRAKE if reacting else CRUISE)
        new = plant.take_events()
        events += new
        reacting = reacting or (react and bool(new))
    return x, events


def by_period(events) -> dict[int, set[str]]:
    out: dict[int, set[str]] = {}
    for e in events:
        out.setdefault(e.period, set()).add(e.kind)
    return out


# fault -> events per period; each is detected in its first period (latency 0, as documented)
STATE_FAULTS = {
    "can_drop@5-6": {5: {"lost"}, 6: {"lost"}},
    "can_delay@5-6": {5: {"lost"}, 6: {"late", "lost"}, 7: {"late"}},
    "can_freeze@5-7": {5: {"frozen_counter"}, 6: {"frozen_counter"}, 7: {"frozen_counter"}},
    "can_checksum@5": {5: {"bad_checksum"}},
}


@pytest.mark.parametrize("spec", list(STATE_FAULTS))
def test_state_frame_faults_are_detected_in_their_period_and_the_vehicle_stops(spawn, spec):
    plant = spawn(faults=[InterfaceFault.parse(spec)], reply_timeout_s=REPLY_TIMEOUT_S)
    x, events = run(plant, 120)
    assert by_period(events) == STATE_FAULTS[spec]
    assert min(e.period for e in events) == START
    assert all(e.message and str(e).startswith("CAN ") for e in events)
    assert all(e.record() == {"kind": "fault", "interface_event": e.kind, "period": e.period, "message": str(e)}
               for e in events)
    assert x[IU] == 0.0 and plant.mode == PlantMode.FOLLOWING     # braked to standstill on command
    # The discarded frames are in the frame log all the same, marked for what they were.
    frames = plant.take_frames()
    if spec.startswith("can_checksum"):
        assert sum(not f["checksum_ok"] for f in frames if f["direction"] == "rx") == len(STATE_MESSAGES)


def test_a_late_state_is_reported_one_period_after_its_own(spawn):
    plant = spawn(faults=[InterfaceFault.parse("can_delay@5")], reply_timeout_s=REPLY_TIMEOUT_S)
    _, events = run(plant, 10, react=False)
    assert by_period(events) == {5: {"lost"}, 6: {"late"}}
    assert [e.period - START for e in events if e.kind == "late"] == [1]     # the documented latency


@pytest.mark.parametrize("spec", ["can_freeze@5-200:command", "can_checksum@5-200:command"])
def test_stale_commands_make_the_plant_brake_to_standstill_on_its_own(spawn, spec):
    """The controller keeps commanding cruise; the plant holds, then stops (stale_periods = 3)."""
    plant = spawn(faults=[InterfaceFault.parse(spec)], reply_timeout_s=REPLY_TIMEOUT_S)
    x, events = run(plant, 120, react=False)
    assert by_period(events) == {5: {"command_stale"}, 6: {"command_stale"}, 7: {"plant_safe_stop"}}
    assert plant.mode == PlantMode.SAFE_STOP and x[IU] == 0.0


def test_lost_commands_are_held_by_the_plant_and_seen_as_lost_replies(spawn):
    plant = spawn(faults=[InterfaceFault.parse("can_drop@5-6:command")], reply_timeout_s=REPLY_TIMEOUT_S)
    x, events = run(plant, 12, react=False)
    assert by_period(events) == {5: {"lost"}, 6: {"lost"}}
    assert plant.mode == PlantMode.FOLLOWING and x[IU] > X0[IU]      # two held periods, then on


def test_a_killed_plant_process_is_dead_in_the_same_period(spawn):
    plant = spawn(faults=[InterfaceFault.parse("plant_kill@5")], reply_timeout_s=REPLY_TIMEOUT_S)
    t0 = time.perf_counter()
    x, events = run(plant, 30)
    assert [(e.period, e.kind) for e in events if e.kind == "plant_dead"] == [(5, "plant_dead")]
    assert by_period(events)[5] == {"plant_dead", "lost"}
    assert all(by_period(events)[k] == {"lost"} for k in range(6, 30))   # every later step is faulty
    assert plant.process.exitcode == -9
    assert x[IU] > X0[IU] and time.perf_counter() - t0 < 10    # last state held; no waiting on the dead


def test_a_silent_plant_elsewhere_is_dead_after_dead_periods(channel):
    """Without the process at hand, only silence tells: dead on the third silent period."""
    dbc = VehicleDbc()
    with PlantProcess(channel, x0=X0) as process:
        plant = CanPlant(channel, dbc=dbc, reply_timeout_s=REPLY_TIMEOUT_S, dead_periods=3)
        try:
            plant.connect(X0, timeout_s=60)
            for _ in range(5):
                plant.step(X0, CRUISE)
            process.kill()
            _, events = run(plant, 8, react=False)
        finally:
            plant.close()
    assert by_period(events) == {5: {"lost"}, 6: {"lost"}, 7: {"lost", "plant_dead"}, 8: {"lost"}, 9: {"lost"},
                                 10: {"lost"}, 11: {"lost"}, 12: {"lost"}}


def test_a_dead_controller_leaves_the_plant_braking_to_standstill(channel):
    """Lock-step plant, controller gone after 3 periods: after patience_s the plant runs on its own
    clock, finds no fresh command for 3 periods and stops. Watched from a passive bus node."""
    dbc = VehicleDbc()
    x0 = np.array([5.0, 0, 0, 0, 0, 0])
    with PlantProcess(channel, x0=x0) as process:
        plant = CanPlant(channel, dbc=dbc, reply_timeout_s=REPLY_TIMEOUT_S)
        monitor = open_bus(channel)
        try:
            plant.connect(x0, timeout_s=60)
            for _ in range(3):
                plant.step(x0, CRUISE)
            plant.close()                        # the controller dies
            deadline, state, mode, frames = time.monotonic() + 20, None, None, {}
            while time.monotonic() < deadline and not (mode == PlantMode.SAFE_STOP and state[IU] == 0.0):
                msg = monitor.recv(timeout=0.5)
                frame = dbc.decode(msg) if msg is not None else None
                if frame is None or not frame.valid or msg.arbitration_id not in dbc.state_ids:
                    continue
                frames.setdefault(frame.counter, {})[frame.name] = frame
                if len(frames[frame.counter]) == len(STATE_MESSAGES):
                    state, mode, _ = dbc.state_of(frames.pop(frame.counter))
            assert process.alive()
        finally:
            monitor.shutdown()
    assert mode == PlantMode.SAFE_STOP and state[IU] == 0.0


def test_the_plant_must_start_where_the_run_does(spawn, channel):
    plant = spawn()
    elsewhere = CanPlant(channel, reply_timeout_s=REPLY_TIMEOUT_S)
    try:
        with pytest.raises(InputError, match="reports the state .* but the run starts at"):
            elsewhere.connect(X0 + np.array([0, 0, 0, 0, 10.0, 0]), timeout_s=30)
    finally:
        elsewhere.close()
    assert plant.process.alive()


def test_no_plant_on_the_channel_is_bad_input(channel):
    with CanPlant(channel) as plant:
        with pytest.raises(InputError, match="no vehicle state on CAN bus .* within 0.2 s"):
            plant.connect(X0, timeout_s=0.2)


@pytest.mark.parametrize("text, message", [
    ("can_drop@5-3", "STOP < START"),
    ("can_drop@5:sideways", "direction must be one of state, command"),
    ("plant_kill@5-6", "plant_kill takes one period"),
    ("can_unplug@5", "KIND one of can_drop"),
])
def test_bad_fault_specs_are_bad_input(text, message):
    with pytest.raises(InputError, match=message):
        InterfaceFault.parse(text)


def test_killing_a_plant_this_run_did_not_start_is_bad_input(channel):
    with pytest.raises(InputError, match="plant_kill needs a plant process this run started"):
        CanPlant(channel, faults=[InterfaceFault.parse("plant_kill@3")])


def test_parsed_faults_default_to_the_state_direction():
    assert InterfaceFault.parse("can_delay@4-6") == InterfaceFault("can_delay", 4, 6, "state")
    assert InterfaceFault.parse("can_freeze@4:command") == InterfaceFault("can_freeze", 4, 4, "command")

"""The plant over the cross-process bus against the in-process plant: same trajectory up to quantisation.

Measured (lock-step, and real time when the controller keeps up; identical): for the open-loop
3.5 m lane change below, |ΔX| ≤ 5.0 mm, |ΔY| ≤ 5.1 mm, |Δu| ≤ 5.0 mm/s, |Δr| ≤ 1.2e-4 rad/s; for
PUADM's closed-loop evasion (sanitation case 1), |ΔX| ≤ 5.9 mm, |ΔY| ≤ 5.2 mm, |Δu| ≤ 5.1 mm/s,
|Δr| ≤ 8.7e-4 rad/s (the MPC answers the quantised state). That is the DBC's half-step (5 mm,
5 mm/s) plus what the commands' own quantisation (0.5 N, 5e-5 rad) adds. There is no period of
delay: the plant applies each command in the period it was sent for; one period of delay would
move Y by 7.5 cm over the lane change (the last test).
"""

import numpy as np
import pytest
from sil_helpers import X0

from sotif.planning.planner import make_planner
from sotif.planning.vehicle import IU, IX, IY, VehicleParams, VehiclePlant
from sotif.scenario.base import ScriptedPerception
from sotif.scenario.closed_loop import make_problem, simulate
from sotif.scenario.record import RunInfo
from sotif.scenario.sanitation import SanitationScenario

DT = 0.033
# Quantisation's share of the difference, per state entry (u, v, r, φ, X, Y): the DBC's half-step
# plus the drift the commands' quantisation adds over the run.
TOLERANCE = np.array([0.01, 0.002, 0.002, 0.0005, 0.01, 0.01])
# PUADM holding its d_req (issue #11) answers the quantised state more sharply: v, r and φ differ by
# up to 3.6e-3 m/s, 3.5e-3 rad/s and 8.4e-4 rad over case 1 (positions and speed as above).
CLOSED_LOOP_TOLERANCE = np.array([0.01, 0.005, 0.005, 0.0015, 0.01, 0.01])


def lane_change(steps: int = 150) -> np.ndarray:
    """A 3.5 m lane change to the left in 3 s at 15 m/s, then straight on, with a little thrust."""
    t = np.arange(steps) * DT
    steer = np.where(t < 3.0, 0.042 * np.sin(2 * np.pi * t / 3.0), 0.0)
    return np.column_stack([np.full(steps, 250.0), steer])


def drive(plant, commands) -> np.ndarray:
    x, states = X0.copy(), []
    for command in commands:
        x = plant.step(x, command)
        states.append(x)
    return np.array(states)


def test_lane_change_over_the_bus_matches_the_in_process_plant(spawn):
    commands = lane_change()
    reference = drive(VehiclePlant(VehicleParams(), DT), commands)
    plant = spawn()
    over_bus = drive(plant, commands)
    assert plant.take_events() == []
    deviation = np.abs(over_bus - reference).max(axis=0)
    assert (deviation <= TOLERANCE).all(), deviation
    assert reference[-1, IY] == pytest.approx(3.5, abs=0.05)               # it did change lanes
    # What the controller sees is what the bus carries: positions on the DBC's 1 cm grid.
    np.testing.assert_allclose(over_bus[:, [IX, IY]] * 100, np.round(over_bus[:, [IX, IY]] * 100), atol=1e-6)
    frames = plant.take_frames()
    assert len(frames) == 4 * len(commands)
    assert {f["direction"] for f in frames} == {"tx", "rx"} and all(f["checksum_ok"] for f in frames)


def test_puadm_closed_loop_over_the_bus_matches_the_in_process_plant(spawn):
    scenario = SanitationScenario()
    problem = make_problem(scenario)

    def run(plant):
        planner = make_planner("puadm", "realtime", road=scenario.road, problem=problem,
                               target_speed=scenario.ego_speed, time_budget_s=None)
        planner.prepare((0, 1))
        source = ScriptedPerception(scenario, scenario.scripted_case(1).label, problem.model.params)
        info = RunInfo("puadm", "realtime", scenario.dt, scenario.name, scenario.params())
        return simulate(planner, plant, source, scenario.initial_state(), scenario.steps, info)

    reference = run(VehiclePlant(problem.model.params, scenario.dt))
    plant = spawn(scenario.initial_state(), params=problem.model.params, dt=scenario.dt)
    over_bus = run(plant)
    assert plant.take_events() == []
    deviation = np.abs(over_bus.states - reference.states).max(axis=0)
    assert (deviation <= CLOSED_LOOP_TOLERANCE).all(), deviation
    assert np.abs(reference.states[:, IY]).max() > 1.0          # PUADM evaded the worker
    assert over_bus.fallback_steps == reference.fallback_steps


def test_real_time_plant_follows_when_the_controller_keeps_up(spawn):
    """On its own clock the plant paces the controller; tolerant of a loaded machine: a command
    that misses the plant's tick is held one period and shows as an event."""
    commands = lane_change(60)
    reference = drive(VehiclePlant(VehicleParams(), DT), commands)
    plant = spawn(lockstep=False)
    over_bus = drive(plant, commands)
    events = plant.take_events()
    deviation = np.abs(over_bus - reference).max(axis=0)
    if not events:
        assert (deviation <= TOLERANCE).all(), deviation
    assert deviation[IY] < 0.05 and deviation[IU] < 0.05, (deviation, events)


def test_one_period_of_delay_would_be_an_order_of_magnitude_larger():
    """What the bus would cost if the plant applied each command one period late."""
    class Delayed(VehiclePlant):
        previous = np.zeros(2)

        def step(self, state, command):
            applied, self.previous = self.previous, np.asarray(command, dtype=float)
            return super().step(state, applied)

    commands = lane_change()
    reference = drive(VehiclePlant(VehicleParams(), DT), commands)
    delayed = drive(Delayed(VehicleParams(), DT), commands)
    deviation = np.abs(delayed - reference).max(axis=0)
    assert deviation[IY] > 5 * TOLERANCE[IY]     # measured: 7.5 cm

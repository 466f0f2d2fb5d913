"""The plant's reaction to the command stream, without a bus or a clock."""

import numpy as np
import pytest
from sil_helpers import X0

from sotif.errors import InputError
from sotif.planning.vehicle import IU, IX, VehicleParams, VehiclePlant
from sotif.sil.dbc import PlantMode, VehicleDbc
from sotif.sil.plant import PlantConfig, PlantNode

DBC = VehicleDbc()
CRUISE = (300.0, 0.0)


def node(**config) -> PlantNode:
    return PlantNode(DBC, VehiclePlant(VehicleParams(), 0.033), X0, PlantConfig(**config))


def command(counter: int, force: float = CRUISE[0], steer: float = CRUISE[1], corrupt: bool = False):
    msg = DBC.command_frame(force, steer, counter)
    return DBC.decode(DBC.reseal(msg, corrupt=True) if corrupt else msg)


def lockstep(n: PlantNode, frame) -> None:
    n.advance(n.receive(frame))


def test_waits_at_the_initial_state_until_the_first_command():
    n = node()
    n.advance(5)
    assert n.mode == PlantMode.WAITING and np.array_equal(n.state, X0) and n.stats.periods == 0
    lockstep(n, command(0))
    assert n.mode == PlantMode.FOLLOWING and n.stats.periods == 1 and n.state[IX] > 0


def test_lockstep_counts_lost_commands_as_held_periods():
    n, reference = node(), VehiclePlant(VehicleParams(), 0.033)
    x = X0.copy()
    for counter in (0, 1, 3):         # the command with counter 2 never arrived
        lockstep(n, command(counter))
    for _ in range(4):
        x = reference.step(x, CRUISE)
    assert n.stats.periods == 4 and n.stats.lost_commands == 1 and n.mode == PlantMode.FOLLOWING
    np.testing.assert_allclose(n.state, x, atol=1e-9)


@pytest.mark.parametrize("counters, periods", [((0, 1, 1, 1, 4), 5), ((0, 1, 1, 3), 4), ((0, 5, 6), 3)])
def test_lockstep_period_count_survives_a_frozen_or_jumping_counter(counters, periods):
    # A repeated counter is one period of a frozen sender; an out-of-sequence jump is one period.
    n = node()
    for counter in counters:
        lockstep(n, command(counter))
    assert n.stats.periods == periods


@pytest.mark.parametrize("bad", ["frozen", "checksum"])
def test_a_stale_command_is_held_then_the_plant_brakes_to_standstill(bad):
    n = node(stale_periods=3)
    for counter in range(3):
        lockstep(n, command(counter))
    for k in range(3, 400):
        frame = command(2) if bad == "frozen" else command(k, corrupt=True)
        lockstep(n, frame)
        if k < 5:
            assert n.mode == PlantMode.HOLDING, k
    assert n.mode == PlantMode.SAFE_STOP and n.stats.safe_stop_period == 5
    assert n.state[IU] == 0.0 and n.stats.periods == 400      # one period per frame, frozen or not
    speed = n.state[IU]
    lockstep(n, command(400 % 16))                               # latched: a good command again changes nothing
    assert n.mode == PlantMode.SAFE_STOP and n.state[IU] == speed


def test_safe_stop_brakes_at_the_configured_deceleration():
    n = node(stale_periods=1, safe_decel=4.0)
    lockstep(n, command(0))
    u = n.state[IU]
    n.advance(10)                          # no command: the plant's own clock ran ten periods
    assert n.mode == PlantMode.SAFE_STOP
    assert (u - n.state[IU]) / (10 * 0.033) == pytest.approx(4.0, rel=0.02)


def test_counter_rules_are_e2e_profile_one():
    n = node()
    lockstep(n, command(0))
    lockstep(n, command(1))
    lockstep(n, command(9))               # jumped by 8 > MaxDeltaCounter: resynchronised, not used
    assert n.stats.wrong_sequence == 1 and n.mode == PlantMode.HOLDING
    lockstep(n, command(10))
    assert n.mode == PlantMode.FOLLOWING
    lockstep(n, command(10))
    assert n.stats.frozen_counter == 1 and n.mode == PlantMode.HOLDING


def test_bad_plant_config_is_bad_input():
    with pytest.raises(InputError, match="stale_periods"):
        PlantConfig(stale_periods=0)
    with pytest.raises(InputError, match="period"):
        PlantConfig(dt=0.0)

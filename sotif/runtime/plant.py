"""Which vehicle plant the online loop drives: the 3-DOF model in process, or the same model over CAN.

    model   :class:`~sotif.planning.vehicle.VehiclePlant`, a function call inside the loop
            (``sotif demo``'s default)
    can     the plant in its own process behind the vehicle interface (docs/sil.md): with a bus or
            channel named, a plant already serving there (``sotif plant``); with neither, a
            private plant process on a private loopback channel, started for the run and
            stopped after it

The loop then sends commands and uses only the state the plant reports. ``clock`` is the plant's:
``lockstep`` (one period per command, so a result does not depend on the machine's load) or
``realtime`` (its own 33 ms clock, as on a HIL target).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

from sotif.errors import InputError
from sotif.planning.vehicle import VehicleParams, VehiclePlant
from sotif.scenario.base import Scenario
from sotif.scenario.closed_loop import make_problem
from sotif.sil import DEFAULT_DBC, BusConfig, CanPlant, InterfaceFault, PlantConfig, VehicleDbc, run_plant
from sotif.sil.plant import PlantStats


@dataclass(frozen=True)
class PlantSetup:
    """The config tree's ``plant`` section. ``bus``, ``channel`` and ``dbc`` are for ``kind`` "can"."""

    kind: Literal["model", "can"] = "model"
    bus: str | None = None        # a python-can interface: sotif-loopback, socketcan, ...
    channel: str | None = None    # its channel: a loopback folder or name, vcan0, ...
    dbc: str | None = None        # the interface's DBC (default: the shipped sotif_vehicle.dbc)
    clock: Literal["lockstep", "realtime"] = "lockstep"

    def __post_init__(self) -> None:
        named = [name for name in ("bus", "channel", "dbc") if getattr(self, name) is not None]
        if self.kind == "model":
            if named:
                raise InputError(f"{', '.join(named)} {'is' if len(named) == 1 else 'are'} for the plant over "
                                 f"CAN: add --plant can (plant.kind 'can')")
            return
        if self.external:
            self.bus_config()     # an unknown bus type or a SocketCAN channel the machine lacks
        if self.dbc is not None:
            VehicleDbc(self.dbc)  # a DBC that lacks the interface's messages

    @property
    def external(self) -> bool:
        """A plant somebody else started, on the bus named (else the run starts its own)."""
        return self.bus is not None or self.channel is not None

    @property
    def lockstep(self) -> bool:
        return self.clock == "lockstep"

    def bus_config(self) -> BusConfig:
        """The bus named; where neither bus nor channel is, SocketCAN's vcan0/can0, else loopback's sil0."""
        return BusConfig.resolve(self.bus, self.channel)


def check_faults(setup: PlantSetup, faults: Sequence) -> None:
    """Faults at the vehicle interface need the plant over CAN; ``plant_kill`` one the run starts."""
    interface = [f for f in faults if isinstance(f, InterfaceFault)]
    if interface and setup.kind != "can":
        raise InputError(f"fault {interface[0].kind}@{interface[0].start} acts on the CAN interface: it needs "
                         f"--plant can (plant.kind 'can')")
    if setup.external and any(f.kind == "plant_kill" for f in interface):
        raise InputError("fault plant_kill kills the plant process a run starts itself: leave out --bus and "
                         "--channel (plant.bus, plant.channel)")


def vehicle_params(scenario: Scenario) -> VehicleParams:
    """The vehicle the scenario's planner models, so that plant and MPC are the same car."""
    return make_problem(scenario).model.params


@contextmanager
def open_plant(setup: PlantSetup, scenario: Scenario, faults: Sequence = ()) -> Iterator[VehiclePlant | CanPlant]:
    """The plant of a run of ``scenario``, at its start; one over CAN is closed (a private plant
    process stopped) on leaving. ``faults``: those at the interface are applied on the bus."""
    check_faults(setup, faults)
    params = vehicle_params(scenario)
    if setup.kind == "model":
        yield VehiclePlant(params, scenario.dt)
        return
    common = dict(params=params, dt=scenario.dt, lockstep=setup.lockstep,
                  faults=[f for f in faults if isinstance(f, InterfaceFault)])
    dbc = setup.dbc or DEFAULT_DBC
    if setup.external:
        with CanPlant(setup.bus_config(), dbc=dbc, **common) as plant:
            plant.connect(scenario.initial_state())
            yield plant
        return
    # A Unix socket's path holds at most 107 bytes: the temporary folder, not the output folder.
    with tempfile.TemporaryDirectory(prefix="sotif-can-") as private:
        with CanPlant.spawn(BusConfig(channel=private), scenario.initial_state(), dbc_path=dbc, **common) as plant:
            yield plant


def serve_plant(setup: PlantSetup, bus: BusConfig, scenario: Scenario, *, periods: int | None = None,
                should_stop: Callable[[], bool] | None = None,
                on_ready: Callable[[], None] | None = None) -> PlantStats:
    """``sotif plant``: the plant of ``scenario`` (its start, its Δt) on ``bus`` until it has moved
    ``periods`` periods or ``should_stop()``; ``on_ready()`` once it serves."""
    if periods is not None and periods < 1:
        raise InputError(f"--periods must be >= 1, got {periods}")
    return run_plant(bus, x0=scenario.initial_state(), params=vehicle_params(scenario),
                     config=PlantConfig(dt=scenario.dt, lockstep=setup.lockstep), dbc_path=setup.dbc or DEFAULT_DBC,
                     max_periods=periods, should_stop=should_stop, on_ready=on_ready)

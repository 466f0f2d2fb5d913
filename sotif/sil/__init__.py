"""Software in the loop: the vehicle plant behind a CAN interface, as on the paper's HIL rig.

The planner and the vehicle exchange an actuation command and the vehicle's state every 33 ms
as CAN frames defined by a DBC (:mod:`sotif.sil.dbc`). The plant runs in its own process on its
own clock (:mod:`sotif.sil.plant`); the controller reaches it through :class:`CanPlant`, which
has :class:`~sotif.planning.vehicle.VehiclePlant`'s interface and reports interface faults as
:class:`InterfaceEvent`. The bus is SocketCAN where the machine has it, else a loopback bus
between processes (:mod:`sotif.sil.loopback`). See docs/sil.md.
"""

from sotif.sil.bus import BusConfig, open_bus
from sotif.sil.controller import EVENT_KINDS, LOSS_OF_CONTROL, CanPlant, InterfaceEvent
from sotif.sil.dbc import DEFAULT_DBC, PlantMode, VehicleDbc
from sotif.sil.faults import KINDS as FAULT_KINDS, InterfaceFault
from sotif.sil.plant import PlantConfig, PlantProcess, run_plant

__all__ = [
    "BusConfig", "CanPlant", "DEFAULT_DBC", "EVENT_KINDS", "FAULT_KINDS", "InterfaceEvent", "InterfaceFault",
    "LOSS_OF_CONTROL", "PlantConfig", "PlantMode", "PlantProcess", "VehicleDbc", "open_bus", "run_plant",
]

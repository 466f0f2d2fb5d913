"""Which CAN bus the two sides meet on: SocketCAN where the machine has it, else the loopback bus."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can

from sotif.errors import InputError
from sotif.sil.loopback import INTERFACE as LOOPBACK, LoopbackBus

_NET = Path("/sys/class/net")
SOCKETCAN_CHANNELS = ("vcan0", "can0")
LOOPBACK_CHANNEL = "sil0"


@dataclass(frozen=True)
class BusConfig:
    """A python-can interface name and its channel (``socketcan``/``vcan0``, ``sotif-loopback``/a folder)."""

    interface: str = LOOPBACK
    channel: str = LOOPBACK_CHANNEL

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"

    @classmethod
    def default(cls) -> BusConfig:
        """SocketCAN's ``vcan0`` or ``can0`` if the machine has one, else the loopback bus."""
        for name in SOCKETCAN_CHANNELS:
            if (_NET / name).exists():
                return cls("socketcan", name)
        return cls()

    @classmethod
    def resolve(cls, interface: str | None = None, channel: str | None = None) -> BusConfig:
        """The bus a user named with ``--bus``/``--channel``, either or both left out."""
        if interface is None and channel is None:
            return cls.default()
        if interface is None:
            interface = "socketcan" if (_NET / channel).exists() else LOOPBACK
        if channel is None:
            if interface == LOOPBACK:
                channel = LOOPBACK_CHANNEL
            elif interface == "socketcan":
                channel = next((n for n in SOCKETCAN_CHANNELS if (_NET / n).exists()), SOCKETCAN_CHANNELS[0])
            else:
                raise InputError(f"CAN bus {interface} needs a channel")
        return cls(interface, channel).check()

    def check(self) -> BusConfig:
        """Rejects an unknown interface, or a SocketCAN channel the machine does not have."""
        if self.interface != LOOPBACK and self.interface not in can.interfaces.VALID_INTERFACES:
            raise InputError(f"unknown CAN bus type {self.interface!r} (expected {LOOPBACK}, socketcan or another "
                             f"python-can interface: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
        if not self.channel:
            raise InputError(f"CAN bus {self.interface} needs a channel")
        if self.interface == "socketcan" and not (_NET / self.channel).exists():
            raise InputError(f"no CAN network interface {self.channel!r} on this machine (create one with "
                             f"`ip link add dev {self.channel} type vcan && ip link set up {self.channel}`, or use "
                             f"--bus {LOOPBACK})")
        return self


def open_bus(config: BusConfig) -> can.BusABC:
    """The bus ``config`` names, opened; any failure to open it is bad input, on one line."""
    config.check()
    try:
        if config.interface == LOOPBACK:
            return LoopbackBus(config.channel)
        return can.Bus(interface=config.interface, channel=config.channel)
    except (can.CanError, OSError, ValueError, NotImplementedError) as exc:
        detail = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError(f"cannot open CAN bus {config} ({detail})") from None

"""Which CAN bus the two sides meet on: SocketCAN where the machine has it, else the loopback bus."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can

from sotif.errors import InputError
from sotif.sil.loopback import INTERFACE as LOOPBACK, LoopbackBus, channel_dir, is_named_channel

_NET = Path("/sys/class/net")
SOCKETCAN_CHANNELS = ("vcan0", "can0")
LOOPBACK_CHANNEL = "sil0"


def _network_interface(name: str) -> bool:
    """A network interface of this machine (a path, as a loopback channel may be, never is one)."""
    return "/" not in name and (_NET / name).exists()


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
            if _network_interface(name):
                return cls("socketcan", name)
        return cls()

    @classmethod
    def resolve(cls, interface: str | None = None, channel: str | None = None) -> BusConfig:
        """The bus a user named with ``--bus``/``--channel``, either or both left out."""
        if interface is None and channel is None:
            return cls.default()
        if interface is None:
            interface = "socketcan" if _network_interface(channel) else LOOPBACK
        if channel is None:
            if interface == LOOPBACK:
                channel = LOOPBACK_CHANNEL
            elif interface == "socketcan":
                channel = next((n for n in SOCKETCAN_CHANNELS if _network_interface(n)), SOCKETCAN_CHANNELS[0])
            else:
                raise InputError(f"CAN bus {interface} needs a channel")
        return cls(interface, channel).check()

    def check(self) -> BusConfig:
        """Rejects an unknown interface, a SocketCAN channel the machine does not have, or a loopback
        channel folder whose parent folder does not exist (a typo)."""
        if self.interface != LOOPBACK and self.interface not in can.interfaces.VALID_INTERFACES:
            raise InputError(f"unknown CAN bus type {self.interface!r} (expected {LOOPBACK}, socketcan or another "
                             f"python-can interface: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
        if not self.channel:
            raise InputError(f"CAN bus {self.interface} needs a channel")
        if self.interface == "socketcan" and not _network_interface(self.channel):
            raise InputError(f"no CAN network interface {self.channel!r} on this machine (create one with "
                             f"`ip link add dev {self.channel} type vcan && ip link set up {self.channel}`, or use "
                             f"--bus {LOOPBACK})")
        if self.interface == LOOPBACK and not is_named_channel(self.channel):
            parent = channel_dir(self.channel).parent
            if not parent.is_dir():
                raise InputError(f"cannot open CAN bus {self} (no folder {parent} to hold the channel)")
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

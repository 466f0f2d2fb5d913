"""Faults at the vehicle interface, injected on the controller's side of the bus.

A fault is ``KIND@START[-STOP][:DIRECTION]`` in periods (= loop steps, inclusive), the same grammar
as the runtime's ``--inject``. DIRECTION is ``state`` (the plant's frames, as the controller
receives them; the default) or ``command`` (the controller's frames, as they go out):

    can_drop@10-11          the frames are lost
    can_delay@10-12         the frames arrive one period late (the queue behind them waits too)
    can_freeze@10-14        the sender's rolling counter stops at its last value (checksum still right)
    can_checksum@10         the frames arrive with a wrong checksum
    plant_kill@40           the plant process is killed (SIGKILL) at the start of period 40

Acting on the wire rather than inside either side, each fault reaches the detection logic exactly
as a real one would: the receiver sees a gap, a stale counter or a checksum that does not match.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import can

from sotif.errors import InputError
from sotif.sil.dbc import VehicleDbc

KINDS = ("can_drop", "can_delay", "can_freeze", "can_checksum", "plant_kill")
DIRECTIONS = ("state", "command")
DELAY_PERIODS = 1
# KIND@START[-STOP][:ARG]: every --inject fault's grammar (sotif.runtime.faults parses the loop's own with it).
SPEC_PATTERN = re.compile(r"^(?P<kind>[a-z_]+)@(?P<start>\d+)(?:-(?P<stop>\d+))?(?::(?P<arg>[a-z0-9_]+))?$")


def spec_kind(text: str) -> str | None:
    """The KIND of a ``KIND@START[-STOP][:ARG]`` spec, or None when it is not one."""
    m = SPEC_PATTERN.match(text.strip())
    return m["kind"] if m else None


def parse_spec(text: str, kinds: Sequence[str], what: str, arg_name: str) -> tuple[str, int, int, str | None]:
    """(kind, start, stop, argument) of a fault spec ``KIND@START[-STOP][:ARG]``: the one grammar of
    the loop's faults and the interface's; the window is inclusive and a lone START is one step."""
    m = SPEC_PATTERN.match(text.strip())
    if not m or m["kind"] not in kinds:
        raise InputError(f"bad {what} {text!r}: expected KIND@START[-STOP][:{arg_name}] with KIND one of "
                         f"{', '.join(kinds)}")
    start = int(m["start"])
    stop = int(m["stop"]) if m["stop"] is not None else start
    if stop < start:
        raise InputError(f"bad {what} {text!r}: STOP < START")
    return m["kind"], start, stop, m["arg"]


@dataclass(frozen=True)
class InterfaceFault:
    kind: str
    start: int
    stop: int
    direction: str = "state"

    def active(self, period: int) -> bool:
        return self.start <= period <= self.stop

    @classmethod
    def parse(cls, text: str) -> InterfaceFault:
        kind, start, stop, arg = parse_spec(text, KINDS, "interface fault", "DIRECTION")
        if kind == "plant_kill":
            if arg is not None or stop != start:
                raise InputError(f"bad interface fault {text!r}: plant_kill takes one period and no argument")
            return cls("plant_kill", start, stop, "state")
        if arg is not None and arg not in DIRECTIONS:
            raise InputError(f"bad interface fault {text!r}: direction must be one of {', '.join(DIRECTIONS)}")
        return cls(kind, start, stop, arg or "state")


class InterfaceFaults:
    """Applies faults to the frames passing the controller's bus, period by period."""

    def __init__(self, faults: Sequence[InterfaceFault], dbc: VehicleDbc):
        self.faults = list(faults)
        self.dbc = dbc
        self._held: dict[str, deque[tuple[int, can.Message]]] = {d: deque() for d in DIRECTIONS}
        self._last_counter: dict[int, int] = {}    # per frame id, before the fault froze it

    @property
    def kills_plant(self) -> bool:
        return any(f.kind == "plant_kill" for f in self.faults)

    def kill_due(self, period: int) -> bool:
        return any(f.kind == "plant_kill" and f.start == period for f in self.faults)

    def _direction(self, msg: can.Message) -> str | None:
        if msg.arbitration_id == self.dbc.command_id:
            return "command"
        return "state" if msg.arbitration_id in self.dbc.state_ids else None

    def _active(self, kind: str, direction: str, period: int) -> bool:
        return any(f.kind == kind and f.direction == direction and f.active(period) for f in self.faults)

    def released(self, direction: str, period: int) -> list[can.Message]:
        """Delayed frames of ``direction`` whose period has come, oldest first. Called before the
        period's own frames pass, so that frames keep their order as on a bus."""
        queue, out = self._held[direction], []
        while queue and queue[0][0] <= period:
            out.append(queue.popleft()[1])
        return out

    def apply(self, msg: can.Message, period: int) -> can.Message | None:
        """``msg`` as the fault of ``period`` leaves it (None: lost or held back for later)."""
        direction = self._direction(msg) if self.faults else None
        if direction is None:
            return msg
        if self._active("can_drop", direction, period):
            return None
        frame = self.dbc.decode(msg)
        if self._active("can_freeze", direction, period):
            frozen = self._last_counter.get(msg.arbitration_id)
            if frozen is not None:
                msg = self.dbc.reseal(msg, counter=frozen)
        elif frame is not None and frame.valid:
            self._last_counter[msg.arbitration_id] = frame.counter
        if self._active("can_checksum", direction, period):
            msg = self.dbc.reseal(msg, corrupt=True)
        if self._active("can_delay", direction, period):
            self._held[direction].append((period + DELAY_PERIODS, msg))
            return None
        return msg

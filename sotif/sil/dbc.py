"""The vehicle interface as a DBC: which frames carry the 3-DOF model's input and state, and how.

One actuation command per period carries eq 14-15's input ``[F_xT, δ_f]``; three state messages
carry ``x = [u, v, r, φ, X, Y]`` (a classic 8-byte CAN frame holds only part of it at realistic
resolutions) plus the plant's mode and the counter of the last command it received. Every message
has a 4-bit rolling counter and a CRC-8 (SAE J1850) over its identifier and payload — the
end-to-end protection an AUTOSAR E2E profile 1 gives, so that a frozen sender, a lost frame and a
corrupted one can each be told apart. The shipped DBC is ``sotif/assets/can/sotif_vehicle.dbc``;
any DBC that defines the same messages and signals (other identifiers, resolutions, ranges or
layouts) works in its place.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from sotif.errors import InputError
from sotif.planning.vehicle import IPHI

DEFAULT_DBC = Path(__file__).resolve().parents[1] / "assets" / "can" / "sotif_vehicle.dbc"

COMMAND_MESSAGE = "SOTIF_Actuation"
COMMAND_SIGNALS = ("ForceRequest", "SteerAngleRequest")           # INPUT_NAMES' order
STATE_MESSAGES = ("SOTIF_VehicleMotion", "SOTIF_VehiclePose", "SOTIF_VehicleStatus")
# (message, signal) of each state entry, in STATE_NAMES' order.
STATE_SIGNALS = (("SOTIF_VehicleMotion", "LongitudinalVelocity"), ("SOTIF_VehicleMotion", "LateralVelocity"),
                 ("SOTIF_VehicleMotion", "YawRate"), ("SOTIF_VehicleStatus", "Heading"),
                 ("SOTIF_VehiclePose", "PositionX"), ("SOTIF_VehiclePose", "PositionY"))
STATUS_SIGNALS = (("SOTIF_VehicleStatus", "PlantMode"), ("SOTIF_VehicleStatus", "CommandEcho"))
COUNTER, CHECKSUM = "Counter", "Checksum"
COUNTER_MODULO = 16


class PlantMode(enum.IntEnum):
    """What the plant applied in a period (the ``PlantMode`` signal)."""

    WAITING = 0      # no command received yet: heartbeat at the initial state
    FOLLOWING = 1    # a fresh, valid command
    HOLDING = 2      # no fresh valid command: the last valid one held
    SAFE_STOP = 3    # too many periods without one: braking to standstill, latched


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF, not reflected."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


@dataclass(frozen=True)
class Frame:
    """A received interface frame, decoded. ``valid`` is False for a bad checksum or length."""

    name: str
    signals: dict[str, float]
    counter: int
    valid: bool


class VehicleDbc:
    """Loads and checks a DBC of the interface; encodes and decodes its frames.

    Signals are quantised by the DBC's resolution and saturated at its range, as a real gateway
    does; the heading travels wrapped to [-π, π].
    """

    def __init__(self, path: str | Path = DEFAULT_DBC):
        import cantools  # its parsers load slowly; only a run over CAN needs them

        self.path = Path(path)
        source = str(self.path)
        if not self.path.is_file():
            raise InputError("no such DBC file", source=source)
        try:
            self.db = cantools.database.load_file(source, database_format="dbc", strict=True)
        except Exception as exc:  # noqa: BLE001 - cantools raises a zoo of parser errors
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise InputError(f"not a readable DBC ({first})", source=source) from None
        required = {COMMAND_MESSAGE: COMMAND_SIGNALS}
        for message, signal in STATE_SIGNALS + STATUS_SIGNALS:
            required.setdefault(message, ())
            required[message] += (signal,)
        self._messages = {}
        for name, signals in required.items():
            try:
                message = self.db.get_message_by_name(name)
            except KeyError:
                raise InputError(f"defines no message {name} (the vehicle interface needs "
                                 f"{', '.join(required)})", source=source) from None
            names = {s.name for s in message.signals}
            for signal in signals + (COUNTER, CHECKSUM):
                if signal not in names:
                    raise InputError(f"message {name} has no signal {signal}", source=source)
            self._check_integer(message, COUNTER, 4, source)
            self._check_integer(message, CHECKSUM, 8, source)
            if not message.cycle_time:
                raise InputError(f"message {name} has no GenMsgCycleTime", source=source)
            self._messages[name] = message
        cycles = {m.cycle_time for m in self._messages.values()}
        if len(cycles) != 1:
            raise InputError(f"the interface's messages must share one GenMsgCycleTime, got {sorted(cycles)} ms",
                             source=source)
        self.period_s = cycles.pop() / 1e3
        self._by_id = {(m.frame_id, m.is_extended_frame): m for m in self._messages.values()}
        self.command_id = self._messages[COMMAND_MESSAGE].frame_id
        self.state_ids = frozenset(self._messages[n].frame_id for n in STATE_MESSAGES)
        # Raw bits of each checksum field, so a received payload can be zeroed there exactly.
        self._checksum_mask = {name: m.encode({s.name: 255 if s.name == CHECKSUM else 0 for s in m.signals},
                                              scaling=False, strict=False)
                               for name, m in self._messages.items()}
        self._ranges = {(name, s.name): _physical_range(s) for name, m in self._messages.items() for s in m.signals}

    @staticmethod
    def _check_integer(message, name: str, bits: int, source: str) -> None:
        signal = message.get_signal_by_name(name)
        if signal.length != bits or signal.is_signed or signal.scale != 1 or signal.offset != 0:
            raise InputError(f"signal {message.name}.{name} must be an unsigned {bits}-bit integer "
                             f"(scale 1, offset 0)", source=source)

    def check_period(self, dt: float) -> None:
        """The DBC's cycle time must be the loop's period: both sides count in the same periods."""
        if abs(self.period_s - dt) > 5e-4:
            raise InputError(f"GenMsgCycleTime is {self.period_s * 1e3:g} ms but the loop's period is "
                             f"{dt * 1e3:g} ms", source=str(self.path))

    # --------------------------------------------------------------------------------- encode
    def _frame(self, name: str, values: dict[str, float], counter: int) -> can.Message:
        message = self._messages[name]
        signals = {s.name: 0 for s in message.signals}
        for signal, value in values.items():
            lo, hi = self._ranges[(name, signal)]
            signals[signal] = min(max(float(value), lo), hi)
        signals[COUNTER] = counter % COUNTER_MODULO
        signals[CHECKSUM] = 0
        signals[CHECKSUM] = self._crc(message, message.encode(signals))
        return can.Message(arbitration_id=message.frame_id, is_extended_id=message.is_extended_frame,
                           data=message.encode(signals), dlc=message.length)

    def _crc(self, message, payload: bytes) -> int:
        mask = self._checksum_mask[message.name]
        zeroed = bytes(b & ~m & 0xFF for b, m in zip(payload, mask))
        ident = message.frame_id.to_bytes(4 if message.is_extended_frame else 2, "little")
        return crc8_sae_j1850(ident + zeroed)

    def command_frame(self, force: float, steer: float, counter: int) -> can.Message:
        return self._frame(COMMAND_MESSAGE, dict(zip(COMMAND_SIGNALS, (force, steer))), counter)

    def state_frames(self, state, mode: PlantMode, echo: int, counter: int) -> list[can.Message]:
        """The period's three state frames, sharing ``counter``."""
        x = np.asarray(state, dtype=float)
        values: dict[str, dict[str, float]] = {name: {} for name in STATE_MESSAGES}
        for i, (message, signal) in enumerate(STATE_SIGNALS):
            values[message][signal] = math.remainder(x[i], 2 * math.pi) if i == IPHI else x[i]
        (mode_msg, mode_sig), (echo_msg, echo_sig) = STATUS_SIGNALS
        values[mode_msg][mode_sig] = int(mode)
        values[echo_msg][echo_sig] = echo % COUNTER_MODULO
        return [self._frame(name, values[name], counter) for name in STATE_MESSAGES]

    def reseal(self, msg: can.Message, *, counter: int | None = None, corrupt: bool = False) -> can.Message:
        """``msg`` with another counter (checksum recomputed: a sender whose counter is stuck) or
        with a wrong checksum (a frame corrupted past the bus's own CRC). For fault injection."""
        message = self._by_id[(msg.arbitration_id, msg.is_extended_id)]
        signals = message.decode(bytes(msg.data), decode_choices=False)
        if counter is not None:
            signals[COUNTER] = counter % COUNTER_MODULO
            signals[CHECKSUM] = 0
            signals[CHECKSUM] = self._crc(message, message.encode(signals))
        if corrupt:
            signals[CHECKSUM] = (int(signals[CHECKSUM]) ^ 0x5A) & 0xFF
        return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           data=message.encode(signals), dlc=msg.dlc, timestamp=msg.timestamp)

    # --------------------------------------------------------------------------------- decode
    def decode(self, msg: can.Message) -> Frame | None:
        """The interface frame ``msg`` carries, or None if it is not one (other traffic)."""
        message = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        if message is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        payload = bytes(msg.data)
        if len(payload) != message.length:
            return Frame(message.name, {}, -1, False)
        signals = message.decode(payload, decode_choices=False)
        valid = int(signals[CHECKSUM]) == self._crc(message, payload)
        return Frame(message.name, signals, int(signals[COUNTER]), valid)

    @staticmethod
    def command_of(frame: Frame) -> np.ndarray:
        return np.array([frame.signals[s] for s in COMMAND_SIGNALS], dtype=float)

    @staticmethod
    def state_of(frames: dict[str, Frame]) -> tuple[np.ndarray, PlantMode, int]:
        """State (heading wrapped), mode and command echo from one period's three state frames."""
        x = np.array([frames[m].signals[s] for m, s in STATE_SIGNALS], dtype=float)
        (mode_msg, mode_sig), (echo_msg, echo_sig) = STATUS_SIGNALS
        return x, PlantMode(int(frames[mode_msg].signals[mode_sig])), int(frames[echo_msg].signals[echo_sig])

    def record(self, msg: can.Message, direction: str, period: int) -> dict:
        """One frame as a JSON-ready log record, the run record's ``sotif.CanFrame``: the raw frame
        and, for an interface frame, its decoded signals (``checksum_ok`` false for a corrupted one)."""
        frame = self.decode(msg)
        return {
            "period": period, "direction": direction, "timestamp": round(float(msg.timestamp), 6),
            "id": msg.arbitration_id, "extended": bool(msg.is_extended_id), "dlc": msg.dlc,
            "data": bytes(msg.data).hex(),
            "name": frame.name if frame else None,
            "signals": {k: float(v) for k, v in frame.signals.items()} if frame else {},
            "checksum_ok": frame.valid if frame else None,
        }


def _physical_range(signal) -> tuple[float, float]:
    """The DBC's [min, max] of a signal, within what its raw bits can hold."""
    bits = signal.length
    raw_lo, raw_hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signal.is_signed else (0, (1 << bits) - 1)
    ends = sorted((raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset))
    lo = ends[0] if signal.minimum is None else max(ends[0], signal.minimum)
    hi = ends[1] if signal.maximum is None else min(ends[1], signal.maximum)
    return float(lo), float(hi)

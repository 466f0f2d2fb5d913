"""The controller's side: a plant reached over CAN, with :class:`VehiclePlant`'s interface.

``CanPlant.step(state, command)`` sends the command and returns the state the plant reports for
that period: decoded, so quantised at the DBC's resolution, never the ``state`` it was given (that
argument only checks, at the first step, that the plant starts where the run does). A period
without a valid state returns the last one received, and the reason becomes an
:class:`InterfaceEvent`. Detection latency, in periods after the fault's first period:

    lost             no valid state for the period by its deadline                      0
    late             a state for an earlier period arrived after that period's deadline 1
    frozen_counter   the state's rolling counter repeated the last accepted one         0
    bad_checksum     a state frame failed its CRC                                       0
    plant_dead       the plant process exited (this run started it)                     0
                     no frame at all for ``dead_periods`` periods (a plant elsewhere)   dead_periods - 1
    command_stale    the plant reports it held the previous command: it did not get a
                     fresh valid one (lost, late, frozen or corrupted command)           0
    plant_safe_stop  the plant reports its safe stop (braking to standstill)            stale_periods - 1

The deadline is ``reply_timeout_s`` after the command went out: generous in lock-step (the plant
answers each command at once, so only a stuck plant misses it, and the result must not depend on
the machine's load), two periods in real time (a command that lands just after the plant's tick
takes effect one period later). Every frame sent and received is kept as a log record.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sotif.errors import InputError
from sotif.planning.vehicle import IPHI, VehicleParams
from sotif.sil.bus import BusConfig, open_bus
from sotif.sil.dbc import COUNTER_MODULO, DEFAULT_DBC, STATE_MESSAGES, Frame, PlantMode, VehicleDbc
from sotif.sil.faults import InterfaceFault, InterfaceFaults
from sotif.sil.plant import PlantConfig, PlantProcess

EVENT_KINDS = ("lost", "late", "frozen_counter", "bad_checksum", "plant_dead", "command_stale", "plant_safe_stop")
# After these the controller no longer commands the vehicle: the plant is gone, or it has taken
# over with its own safe stop. The online loop answers them with the minimal-risk manoeuvre at once.
LOSS_OF_CONTROL = frozenset({"plant_dead", "plant_safe_stop"})
LOCKSTEP_REPLY_TIMEOUT_S = 1.0
MAX_ABANDONED = 4              # periods whose state, arriving later, is recognised as late
_POLL_S = 0.01                 # how often a wait checks that the plant process still lives
_START_TOLERANCE = 0.05        # a reported initial state this close to the run's is the same start
_FAILED = ("bad_checksum", "frozen_counter")


@dataclass(frozen=True)
class InterfaceEvent:
    """One interface fault the controller detected, in the period (loop step) it was detected."""

    kind: str
    period: int
    message: str

    def __str__(self) -> str:
        return f"CAN {self.kind}: {self.message}"

    def record(self) -> dict:
        """A JSON record of the event for a log outside the online loop (the loop logs it as a typed
        ``/events`` fault of the run record, ``fault`` "interface", ``detail`` the kind)."""
        return {"kind": "fault", "interface_event": self.kind, "period": self.period, "message": str(self)}


class CanPlant:
    """``step(state, command) -> next_state``, ``params`` and ``dt``, as :class:`VehiclePlant`."""

    def __init__(self, bus: BusConfig, *, params: VehicleParams | None = None, dt: float = 0.033,
                 dbc: str | Path | VehicleDbc = DEFAULT_DBC, lockstep: bool = True,
                 process: PlantProcess | None = None, faults: Sequence[InterfaceFault] = (),
                 reply_timeout_s: float | None = None, dead_periods: int = 3):
        self.params = params or VehicleParams()
        self.dt = float(dt)
        self.dbc = dbc if isinstance(dbc, VehicleDbc) else VehicleDbc(dbc)
        self.dbc.check_period(self.dt)
        self.faults = InterfaceFaults(faults, self.dbc)
        if self.faults.kills_plant and process is None:
            raise InputError("plant_kill needs a plant process this run started, not one elsewhere on the bus")
        if dead_periods < 1:
            raise InputError(f"dead_periods must be >= 1, got {dead_periods}")
        self.bus_config = bus
        self.lockstep = lockstep
        self.process = process
        self.reply_timeout_s = reply_timeout_s or (LOCKSTEP_REPLY_TIMEOUT_S if lockstep else 2 * self.dt)
        self.dead_periods = dead_periods
        self.period = 0
        self.state: np.ndarray | None = None
        self.mode: PlantMode | None = None
        self.last_round_trip_s: float | None = None
        self._owns_process = False
        self._counter = 0
        self._last_set_counter: int | None = None
        self._abandoned: deque[int] = deque(maxlen=MAX_ABANDONED)
        self._silent = 0
        self._silent_dead = False
        self._exited = False
        self._events: list[InterfaceEvent] = []
        self._frames: list[dict] = []
        self.bus = open_bus(bus)

    @classmethod
    def spawn(cls, bus: BusConfig, x0, *, params: VehicleParams | None = None, dt: float = 0.033,
              dbc_path: str | Path = DEFAULT_DBC, lockstep: bool = True, plant: PlantConfig | None = None,
              connect_timeout_s: float = 60.0, **kwargs) -> CanPlant:
        """Start the plant in its own process at ``x0``, connect, and own the process (``close`` stops it)."""
        config = plant or PlantConfig(dt=dt, lockstep=lockstep)
        process = PlantProcess(bus, x0=x0, params=params, config=config, dbc_path=dbc_path)
        try:
            can_plant = cls(bus, params=params, dt=dt, dbc=dbc_path, lockstep=config.lockstep, process=process,
                            **kwargs)
        except BaseException:
            process.stop()
            raise
        can_plant._owns_process = True
        try:
            can_plant.connect(x0, timeout_s=connect_timeout_s)
        except BaseException:
            can_plant.close()
            raise
        return can_plant

    # --------------------------------------------------------------------------------- public
    def connect(self, expected=None, timeout_s: float = 30.0) -> np.ndarray:
        """Wait for the plant's first state (its heartbeat); check it against ``expected``."""
        deadline = time.perf_counter() + timeout_s
        pending: dict[int, dict[str, Frame]] = {}
        while time.perf_counter() < deadline:
            if self.process is not None and not self.process.alive():
                raise RuntimeError(f"the plant process on CAN bus {self.bus_config} exited with status "
                                   f"{self.process.exitcode} before sending its state")
            msg = self.bus.recv(timeout=_POLL_S)
            frame = self.dbc.decode(msg) if msg is not None else None
            if frame is None or not frame.valid or msg.arbitration_id not in self.dbc.state_ids:
                continue
            group = pending.setdefault(frame.counter, {})
            group[frame.name] = frame
            if len(group) == len(STATE_MESSAGES):
                x, self.mode, _ = self.dbc.state_of(group)
                self._last_set_counter = frame.counter
                if expected is not None:
                    expected = np.asarray(expected, dtype=float)
                    x[IPHI] = _unwrap(x[IPHI], expected[IPHI])
                    if np.abs(x - expected).max() > _START_TOLERANCE:
                        raise InputError(f"the plant on CAN bus {self.bus_config} reports the state "
                                         f"{np.round(x, 3).tolist()} but the run starts at "
                                         f"{np.round(expected, 3).tolist()}: restart it at the run's start")
                self.state = x
                return x.copy()
        raise InputError(f"no vehicle state on CAN bus {self.bus_config} within {timeout_s:g} s "
                         f"(is `sotif plant` running on that bus and channel?)")

    def step(self, state, command) -> np.ndarray:
        """Send ``command = [F_xT, δ_f]`` for this period; the state the plant reports after it."""
        if self.state is None:
            self.connect(state)
        k = self.period
        self.period += 1
        if self.faults.kill_due(k):
            self.process.kill()
        force, steer = (float(v) for v in np.asarray(command, dtype=float).ravel()[:2])
        intended = self._counter
        self._counter = (self._counter + 1) % COUNTER_MODULO
        expected_echo = intended
        for msg in self.faults.released("command", k):
            self._send(msg, k)
        sent = self.faults.apply(self.dbc.command_frame(force, steer, intended), k)
        if sent is not None:
            self._send(sent, k)
            expected_echo = self.dbc.decode(sent).counter
        t_sent = time.perf_counter()
        result, flags, seen = self._receive(k, expected_echo, t_sent)
        self._account(k, expected_echo, result, flags, seen, t_sent)
        return self.state.copy()

    def take_events(self) -> list[InterfaceEvent]:
        events, self._events = self._events, []
        return events

    def take_frames(self) -> list[dict]:
        """Every frame sent and received since the last call, as :meth:`VehicleDbc.record` dicts."""
        frames, self._frames = self._frames, []
        return frames

    def close(self) -> None:
        self.bus.shutdown()
        if self._owns_process:
            self.process.stop()

    def __enter__(self) -> CanPlant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------------------------- private
    def _send(self, msg, period: int) -> None:
        msg.timestamp = time.time()
        self.bus.send(msg)
        self._frames.append(self.dbc.record(msg, "tx", period))

    def _deadline(self, t_sent: float) -> float:
        if self._exited:
            return t_sent                     # nobody can answer: only what is already queued
        if self._silent_dead:
            return t_sent + min(self.reply_timeout_s, self.dt)
        return t_sent + self.reply_timeout_s

    def _receive(self, k: int, expected_echo: int, t_sent: float):
        """Frames until the period's state set arrives, the deadline passes, or the reply came
        and failed. Returns ``((x, mode, counter) | None, flags, frames seen)``."""
        deadline = self._deadline(t_sent)
        queue = deque(self.faults.released("state", k))
        pending: dict[int, dict[str, Frame]] = {}
        flags: set[str] = set()
        seen = failed = 0
        while True:
            if queue:
                msg = queue.popleft()
            else:
                if self.process is not None and not self._exited and not self.process.alive():
                    self._exited = True
                    self._event("plant_dead", k, f"the plant process exited (status {self.process.exitcode})")
                    deadline = t_sent
                remaining = deadline - time.perf_counter()
                msg = self.bus.recv(timeout=max(0.0, min(remaining, _POLL_S if self.process else remaining)))
                if msg is None:
                    if remaining <= 0:
                        return None, flags, seen
                    continue
                msg = self.faults.apply(msg, k)
                if msg is None:
                    continue
            self._frames.append(self.dbc.record(msg, "rx", k))
            frame = self.dbc.decode(msg)
            if frame is None or msg.arbitration_id not in self.dbc.state_ids:
                continue
            seen += 1
            if not frame.valid or frame.counter == self._last_set_counter:
                flags.add("bad_checksum" if not frame.valid else "frozen_counter")
                failed += 1
                if failed >= len(STATE_MESSAGES) and not pending:
                    return None, flags, seen      # the reply came, and every frame of it failed
                continue
            group = pending.setdefault(frame.counter, {})
            group[frame.name] = frame
            if len(group) < len(STATE_MESSAGES):
                continue
            del pending[frame.counter]
            x, mode, echo = self.dbc.state_of(group)
            if mode != PlantMode.WAITING and echo == expected_echo:
                return (x, mode, frame.counter), flags, seen
            if mode != PlantMode.WAITING and echo in self._abandoned:
                flags.add("late")

    def _account(self, k: int, expected_echo: int, result, flags: set[str], seen: int, t_sent: float) -> None:
        if "late" in flags:
            self._event("late", k, "a state for an earlier period arrived after its deadline (discarded)")
        if "bad_checksum" in flags:
            self._event("bad_checksum", k, "state frame with a wrong checksum (discarded)")
        if "frozen_counter" in flags:
            self._event("frozen_counter", k, f"state counter stuck at {self._last_set_counter} (stale data discarded)")
        self._silent = 0 if seen else self._silent + 1
        if seen:
            self._silent_dead = False
        elif self._silent >= self.dead_periods and not self._silent_dead and not self._exited:
            self._silent_dead = True
            self._event("plant_dead", k, f"no frame from the plant for {self._silent} periods")
        if result is None:
            self.last_round_trip_s = None
            self._abandoned.append(expected_echo)
            if not flags & set(_FAILED):
                self._event("lost", k, f"no valid state by the deadline ({self.reply_timeout_s * 1e3:.0f} ms); "
                                       "holding the last one")
            return
        x, mode, counter = result
        self.last_round_trip_s = time.perf_counter() - t_sent
        x[IPHI] = _unwrap(x[IPHI], self.state[IPHI])
        self.state = x
        self._last_set_counter = counter
        if mode == PlantMode.HOLDING:
            self._event("command_stale", k, "the plant got no fresh valid command and held the previous one")
        if mode == PlantMode.SAFE_STOP and self.mode != PlantMode.SAFE_STOP:
            self._event("plant_safe_stop", k, "the plant stopped following commands and brakes to standstill")
        self.mode = mode

    def _event(self, kind: str, period: int, message: str) -> None:
        self._events.append(InterfaceEvent(kind, period, message))


def _unwrap(phi: float, reference: float) -> float:
    """The heading nearest ``reference`` that equals ``phi`` modulo 2π (the bus carries it wrapped)."""
    return reference + math.remainder(phi - reference, 2 * math.pi)

"""The vehicle side: the 3-DOF plant in its own process, reading commands and publishing state.

Two clocks:

- **real time** (default, what a HIL target does): every period the plant applies the newest
  fresh valid command received since the previous period, advances one period, and publishes the
  state, whether or not a command came;
- **lock-step**: the plant advances when a command frame arrives, by as many periods as the
  command's rolling counter advanced (a jump of two means one command was lost, and that period
  holds the previous command), so a closed-loop result does not depend on how loaded the machine
  is. If no command comes for ``patience_s`` the plant falls back to its own clock, so a
  controller that dies still gets the vehicle stopped.

A command is *fresh and valid* if its checksum is right and its counter advanced by 1 to
``MAX_COUNTER_DELTA`` since the last valid one (AUTOSAR E2E's MaxDeltaCounter). Safe reaction
to stale commands: a period without one holds the last valid command (``Holding``); after
``stale_periods`` such periods in a row the plant brakes to standstill at ``safe_decel`` with the
wheels straight (``SafeStop``), latched until the plant restarts. Until the first command the
plant publishes its initial state every period (``Waiting``), without moving.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sotif.errors import InputError
from sotif.planning.vehicle import NX, VehicleParams, VehiclePlant
from sotif.sil.bus import BusConfig, open_bus
from sotif.sil.dbc import COUNTER_MODULO, DEFAULT_DBC, Frame, PlantMode, VehicleDbc

MAX_COUNTER_DELTA = 3


@dataclass(frozen=True)
class PlantConfig:
    dt: float = 0.033
    lockstep: bool = False
    stale_periods: int = 3          # periods without a fresh valid command before the safe stop
    safe_decel: float = 5.0         # m/s², the safe stop's braking
    # Lock-step: silence after which the plant runs on its own clock. Longer than the controller's
    # reply deadline (1 s) plus a loop step, so a period whose reply was lost never trips it.
    patience_s: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise InputError(f"plant period must be positive, got {self.dt!r}")
        if self.stale_periods < 1:
            raise InputError(f"stale_periods must be >= 1, got {self.stale_periods}")
        if not (self.safe_decel > 0 and self.patience_s > 0):
            raise InputError("safe_decel and patience_s must be positive")


@dataclass
class PlantStats:
    periods: int = 0
    published: int = 0
    commands: int = 0
    bad_checksum: int = 0
    frozen_counter: int = 0
    wrong_sequence: int = 0
    lost_commands: int = 0
    stale_periods: int = 0
    overruns: int = 0                    # real time: periods the plant itself was late for
    safe_stop_period: int | None = None
    final_state: list[float] | None = None

    def record(self) -> dict:
        return asdict(self)


class PlantNode:
    """The plant's logic, without a bus or a clock: command frames in, state frames out."""

    def __init__(self, dbc: VehicleDbc, plant: VehiclePlant, x0, config: PlantConfig):
        self.dbc = dbc
        self.plant = plant
        self.config = config
        self.state = np.asarray(x0, dtype=float).copy()
        if self.state.shape != (NX,):
            raise InputError(f"initial state must have {NX} entries, got shape {self.state.shape}")
        self.mode = PlantMode.WAITING
        self.command = np.zeros(2)
        self.stats = PlantStats()
        self._pending: np.ndarray | None = None     # fresh valid command for the next period
        self._last_valid: int | None = None        # E2E freshness: the last valid counter
        self._virtual_counter: int | None = None   # lock-step: the counter of the last period counted
        self._last_received: int | None = None
        self._echo = 0
        self._stale = 0
        self._publish_counter = 0

    def receive(self, frame: Frame) -> int:
        """Take in one actuation frame. Returns the periods it accounts for in lock-step: the jump
        of its counter over the one expected, 1 for a frame whose counter did not advance."""
        self.stats.commands += 1
        if frame.counter >= 0:
            self._echo = frame.counter
        periods = self._lockstep_periods(frame.counter)
        if not frame.valid:
            self.stats.bad_checksum += 1
            return periods
        delta = 1 if self._last_valid is None else (frame.counter - self._last_valid) % COUNTER_MODULO
        if delta == 0:
            self.stats.frozen_counter += 1
            return periods
        self._last_valid = frame.counter
        if delta > MAX_COUNTER_DELTA:   # out of sequence: resynchronise on it, but do not use it
            self.stats.wrong_sequence += 1
            return periods
        self.stats.lost_commands += delta - 1
        self._pending = self.dbc.command_of(frame)
        return periods

    def _lockstep_periods(self, counter: int) -> int:
        # Counted from the counter a frame of the next period would carry, so that a frame that
        # repeats its predecessor's counter (a frozen sender) still accounts for its own period,
        # and only a jump means periods whose frames were lost.
        repeated = counter == self._last_received
        expected, self._last_received = self._virtual_counter, counter
        if expected is None or counter < 0:
            self._virtual_counter = counter if counter >= 0 else None
            return 1
        jump = (counter - expected) % COUNTER_MODULO
        if not repeated and 1 <= jump <= MAX_COUNTER_DELTA:
            self._virtual_counter = counter
            return jump
        self._virtual_counter = (expected + 1) % COUNTER_MODULO if repeated else counter
        return 1

    def advance(self, periods: int = 1) -> None:
        """``periods`` periods; a fresh command received since the last call applies to the last
        one (the earlier ones are those whose command was lost: they hold the previous one)."""
        fresh, self._pending = self._pending, None
        for _ in range(periods - 1):
            self._tick(None)
        self._tick(fresh)

    def _tick(self, fresh: np.ndarray | None) -> None:
        if fresh is not None and self.mode != PlantMode.SAFE_STOP:
            self.command, self._stale, self.mode = fresh, 0, PlantMode.FOLLOWING
        elif self.mode == PlantMode.WAITING:
            return   # not engaged yet: held at the initial state
        elif self.mode != PlantMode.SAFE_STOP:
            self._stale += 1
            self.stats.stale_periods += 1
            self.mode = PlantMode.HOLDING
            if self._stale >= self.config.stale_periods:
                self.mode = PlantMode.SAFE_STOP
                self.stats.safe_stop_period = self.stats.periods
        applied = self.command
        if self.mode == PlantMode.SAFE_STOP:
            applied = np.array([-self.plant.params.mass * self.config.safe_decel, 0.0])
        self.state = self.plant.step(self.state, applied)
        self.stats.periods += 1

    def publish(self):
        frames = self.dbc.state_frames(self.state, self.mode, self._echo, self._publish_counter)
        self._publish_counter += 1
        self.stats.published += 1
        return frames


def run_plant(bus: BusConfig, *, x0, params: VehicleParams | None = None, config: PlantConfig = PlantConfig(),
              dbc_path: str | Path = DEFAULT_DBC, max_periods: int | None = None,
              should_stop: Callable[[], bool] | None = None, on_ready: Callable[[], None] | None = None) -> PlantStats:
    """Serve the plant on ``bus`` until ``max_periods`` periods passed or ``should_stop()``;
    ``on_ready()`` once the bus is open and the plant about to publish.

    Returns the plant's counts (commands, faults seen, the period the safe stop began)."""
    dbc = VehicleDbc(dbc_path)
    dbc.check_period(config.dt)
    node = PlantNode(dbc, VehiclePlant(params or VehicleParams(), config.dt), x0, config)
    stop = should_stop or (lambda: False)
    can_bus = open_bus(bus)
    if on_ready is not None:
        on_ready()
    try:
        _serve(can_bus, node, dbc, config, max_periods, stop)
    finally:
        can_bus.shutdown()
    node.stats.final_state = [float(v) for v in node.state]
    return node.stats


def _serve(can_bus, node: PlantNode, dbc: VehicleDbc, config: PlantConfig, max_periods: int | None,
           stop: Callable[[], bool]) -> None:
    def send(frames):
        for frame in frames:
            can_bus.send(frame)

    def done() -> bool:
        return (max_periods is not None and node.stats.periods >= max_periods) or stop()

    dt = config.dt
    clocked = not config.lockstep
    next_tick = time.monotonic() + dt
    last_command = time.monotonic()
    send(node.publish())
    while not done():
        if clocked or node.mode == PlantMode.WAITING:
            wait = next_tick - time.monotonic()
        else:
            wait = last_command + config.patience_s - time.monotonic()
        msg = can_bus.recv(timeout=max(wait, 0.0))
        frame = dbc.decode(msg) if msg is not None else None
        if frame is not None and msg.arbitration_id == dbc.command_id:
            periods = node.receive(frame)
            last_command = time.monotonic()
            if not clocked:
                node.advance(periods)
                send(node.publish())
                next_tick = time.monotonic() + dt
            continue
        now = time.monotonic()
        if not clocked and node.mode != PlantMode.WAITING and now >= last_command + config.patience_s:
            clocked = True       # the controller went silent: from now on, the plant's own clock
            next_tick = now
        if now < next_tick:
            continue
        behind = int((now - next_tick) // dt)    # a plant late by whole periods still lives them
        node.stats.overruns += behind
        node.advance(behind + 1)
        send(node.publish())
        next_tick += (behind + 1) * dt


# ------------------------------------------------------------------------------ own process
def _plant_main(bus: BusConfig, x0: list[float], params: VehicleParams, config: PlantConfig, dbc_path: str,
                max_periods: int | None, parent_pid: int) -> None:
    # An orphaned plant (its controller was killed) stops instead of ticking forever.
    run_plant(bus, x0=x0, params=params, config=config, dbc_path=dbc_path, max_periods=max_periods,
              should_stop=lambda: os.getppid() != parent_pid)


class PlantProcess:
    """:func:`run_plant` in a spawned child process, stopped with the parent at the latest."""

    def __init__(self, bus: BusConfig, *, x0, params: VehicleParams | None = None,
                 config: PlantConfig = PlantConfig(), dbc_path: str | Path = DEFAULT_DBC,
                 max_periods: int | None = None):
        bus.check()
        VehicleDbc(dbc_path).check_period(config.dt)    # bad input fails here, not in the child
        self.bus = bus
        context = multiprocessing.get_context("spawn")
        self._process = context.Process(
            target=_plant_main, name="sotif-plant", daemon=True,
            args=(bus, [float(v) for v in np.asarray(x0, dtype=float)], params or VehicleParams(), config,
                  str(dbc_path), max_periods, os.getpid()))
        self._process.start()

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def alive(self) -> bool:
        return self._process.is_alive()

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode

    def kill(self) -> None:
        """SIGKILL: the plant dies mid-period, as a crashed target would."""
        if self._process.is_alive():
            self._process.kill()
        self._process.join(timeout=5.0)

    def stop(self, timeout: float = 5.0) -> None:
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout)
        if self._process.is_alive():
            self.kill()
        self._process.join(timeout)

    def __enter__(self) -> PlantProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
